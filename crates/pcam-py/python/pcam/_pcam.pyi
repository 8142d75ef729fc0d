"""Type stubs of the extension module ``pcam._pcam`` (re-exported by ``pcam``)."""

import os
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Tuple, TypedDict, Union, final, overload

import numpy as np
import numpy.typing as npt

__version__: str
__all__ = [
    "__version__",
    "CONVENTION",
    "NUM_NEIGHBORS",
    "PcamError",
    "FileReadError",
    "MalformedFileError",
    "UnsupportedFormatError",
    "EmptyCloudError",
    "TooFewPointsError",
    "NonFiniteCoordinateError",
    "DegenerateGeometryError",
    "NoConfidentMatchesError",
    "InvalidWeightsError",
    "SafetensorsError",
    "InvalidOptionError",
    "TooManyPointsError",
    "OnnxError",
    "CancelledError",
    "InvalidBatchError",
    "InternalError",
    "ModelNotFoundError",
    "Model",
    "Registration",
    "register",
    "register_many",
    "read_point_cloud",
    "write_point_cloud",
    "evaluate",
    "has_bundled_model",
    "_synthetic_model_bytes",
    "_panic_for_test",
    "_read_pairs",
    "_presets",
    "_core_error_for_test",
    "_batch_settings_record",
    "BatchPlan",
    "_write_text_atomic",
    "cli_main",
    "_EXCEPTION_NAMES",
    "_CORE_VARIANTS",
    "_SETTING_VALUES",
    "_OPTION_DEFAULTS",
]
CONVENTION: str
NUM_NEIGHBORS: int

_PathLike = Union[str, "os.PathLike[str]"]
#: An (N, 3) float32 / float64 array (any layout), an array-like numpy converts to one, or a path.
_CloudLike = Union[npt.ArrayLike, _PathLike]
_MapName = Literal["soft", "sparse"]
_RefineName = Literal["none", "icp", "icp-plane", "opt"]
_ReasonCode = Literal[
    "low_fitness",
    "low_fitness_not_tight",
    "loose_fit",
    "ambiguous",
    "free_space_crossed",
    "chosen_over_closer_fit",
    "reverse_disagrees",
    "fine_refused",
]
_ModelLike = Union["Model", _PathLike, None]
_MatrixLike = Union[npt.ArrayLike, "Registration"]

class PcamError(Exception):
    """Base class of every error raised by pcam's computations."""

class FileReadError(PcamError, OSError):
    path: str
    errno: Optional[int]  # type: ignore[assignment]

class MalformedFileError(PcamError, ValueError):
    path: str
    format: str
    reason: str

class UnsupportedFormatError(PcamError, ValueError):
    path: str
    reason: str

class EmptyCloudError(PcamError, ValueError):
    which: str

class TooFewPointsError(PcamError, ValueError):
    which: str
    num_points: int
    num_neighbors: int
    before_voxel: Optional[int]

class NonFiniteCoordinateError(PcamError, ValueError):
    which: str
    index: int

class DegenerateGeometryError(PcamError, ValueError):
    reason: str

class NoConfidentMatchesError(PcamError):
    threshold: Optional[float]
    top_n: Optional[int]

class InvalidWeightsError(PcamError, ValueError):
    source_name: str
    reason: str

class SafetensorsError(PcamError, ValueError):
    source_name: str
    reason: str

class InvalidOptionError(PcamError, ValueError):
    name: str
    reason: str

class TooManyPointsError(PcamError, ValueError):
    which: str
    num_points: int
    limit: int

class OnnxError(PcamError, RuntimeError): ...
class CancelledError(PcamError): ...

class InvalidBatchError(PcamError, ValueError):
    reason: str

class InternalError(PcamError, RuntimeError): ...
class ModelNotFoundError(PcamError, LookupError):
    name: str
    reason: str

class _PointCounts(TypedDict):
    input: int
    voxelized: int
    sampled: int

class _PairMetrics(TypedDict):
    re: float
    te: float
    success: bool

class _Evaluation(TypedDict):
    recall: float
    re_all: float
    te_all: float
    re: Optional[float]
    te: Optional[float]
    num_pairs: int
    num_success: int
    rot_threshold: float
    trans_threshold: float
    pairs: List[_PairMetrics]

@final
class Registration:
    """The result of :func:`register` (transforms are ``target_from_source``)."""

    @property
    def target_from_source(self) -> npt.NDArray[np.float64]: ...
    @property
    def network_target_from_source(self) -> npt.NDArray[np.float64]: ...
    @property
    def rotation(self) -> npt.NDArray[np.float64]: ...
    @property
    def translation(self) -> npt.NDArray[np.float64]: ...
    @property
    def fitness(self) -> float: ...
    @property
    def inlier_rmse(self) -> float: ...
    @property
    def fitness_distance(self) -> float: ...
    @property
    def information_matrix(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def covariance(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def weights(self) -> npt.NDArray[np.float64]: ...
    @property
    def weights_raw(self) -> npt.NDArray[np.float32]: ...
    @property
    def matches(self) -> Tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    @property
    def target_points(self) -> npt.NDArray[np.float64]: ...
    @property
    def matched_indices(self) -> Optional[npt.NDArray[np.uint32]]: ...
    @property
    def timings(self) -> Dict[str, float]: ...
    @property
    def safeguard_fired(self) -> bool: ...
    @property
    def confidence_mass(self) -> float: ...
    @property
    def num_confident(self) -> int: ...
    @property
    def map(self) -> _MapName: ...
    @property
    def refinement(self) -> _RefineName: ...
    @property
    def reliable(self) -> Optional[bool]: ...
    @property
    def reliability_reasons(self) -> List[str]: ...
    @property
    def reliability_codes(self) -> List[_ReasonCode]: ...
    @property
    def free_space_violation(self) -> Optional[float]: ...
    @property
    def planar_warning(self) -> bool: ...
    @property
    def source_counts(self) -> _PointCounts: ...
    @property
    def target_counts(self) -> _PointCounts: ...
    @property
    def model_name(self) -> str: ...
    @property
    def seed(self) -> int: ...
    def to_dict(self) -> Dict[str, Any]: ...
    def to_json(self, indent: Optional[int] = 2) -> str: ...

@final
class Model:
    """A PCAM network loaded from safetensors weights; immutable and thread-safe."""

    @staticmethod
    def load(
        path: _PathLike,
        *,
        backend: Literal["native", "onnx"] = "native",
        onnx_model: Optional[_PathLike] = None,
        onnx_provider: str = "cpu",
        onnx_library: Optional[_PathLike] = None,
    ) -> "Model": ...
    @staticmethod
    def from_bytes(data: bytes, name: str = "<bytes>") -> "Model": ...
    @staticmethod
    def default(
        *,
        backend: Literal["native", "onnx"] = "native",
        onnx_model: Optional[_PathLike] = None,
        onnx_provider: str = "cpu",
        onnx_library: Optional[_PathLike] = None,
    ) -> "Model": ...
    def with_backend(
        self,
        backend: Literal["native", "onnx"],
        *,
        onnx_model: Optional[_PathLike] = None,
        onnx_provider: str = "cpu",
        onnx_library: Optional[_PathLike] = None,
    ) -> "Model": ...
    @property
    def backend(self) -> Literal["native", "onnx"]: ...
    @property
    def name(self) -> str: ...
    @property
    def default_map(self) -> _MapName: ...
    @property
    def metadata(self) -> Dict[str, str]: ...
    @property
    def sha256(self) -> str: ...
    @property
    def origin(self) -> str: ...
    def register(
        self,
        source: _CloudLike,
        target: _CloudLike,
        *,
        voxel: Optional[float] = None,
        num_points: Optional[int] = None,
        map: Optional[_MapName] = None,
        threshold: Optional[float] = None,
        top_n: Optional[int] = None,
        refine: Optional[_RefineName] = None,
        icp_distance: Optional[float] = None,
        fitness_distance: Optional[float] = None,
        safeguard: Optional[float] = None,
        center: Optional[bool] = None,
        rotation_search: Optional[Literal["none", "yaw", "full", "data", "data-then-full", "auto"]] = None,
        units: Optional[Literal["scale-free", "metric"]] = None,
        precision: Optional[Literal["f32", "bf16"]] = None,
        seed: int = 0,
        max_points: int = 50_000_000,
        fine: Optional[bool] = None,
        sensors_at_origin: Optional[bool] = None,
        reverse_check: Optional[bool] = None,
    ) -> Registration: ...

def register(
    source: _CloudLike,
    target: _CloudLike,
    *,
    voxel: Optional[float] = None,
    num_points: Optional[int] = None,
    map: Optional[_MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[_RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: Optional[bool] = None,
    rotation_search: Optional[Literal["none", "yaw", "full", "data", "data-then-full", "auto"]] = None,
    units: Optional[Literal["scale-free", "metric"]] = None,
    precision: Optional[Literal["f32", "bf16"]] = None,
    seed: int = 0,
    max_points: int = 50_000_000,
    fine: Optional[bool] = None,
    sensors_at_origin: Optional[bool] = None,
    reverse_check: Optional[bool] = None,
    model: _ModelLike = None,
) -> Registration: ...
@overload
def register_many(
    pairs: Sequence[Tuple[_CloudLike, _CloudLike]],
    *,
    threads: Optional[int] = None,
    return_exceptions: Literal[False] = False,
    voxel: Optional[float] = None,
    num_points: Optional[int] = None,
    map: Optional[_MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[_RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: Optional[bool] = None,
    rotation_search: Optional[Literal["none", "yaw", "full", "data", "data-then-full", "auto"]] = None,
    units: Optional[Literal["scale-free", "metric"]] = None,
    precision: Optional[Literal["f32", "bf16"]] = None,
    seed: int = 0,
    max_points: int = 50_000_000,
    fine: Optional[bool] = None,
    sensors_at_origin: Optional[bool] = None,
    reverse_check: Optional[bool] = None,
    model: _ModelLike = None,
) -> List[Registration]: ...
@overload
def register_many(
    pairs: Sequence[Tuple[_CloudLike, _CloudLike]],
    *,
    threads: Optional[int] = None,
    return_exceptions: bool,
    voxel: Optional[float] = None,
    num_points: Optional[int] = None,
    map: Optional[_MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[_RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: Optional[bool] = None,
    rotation_search: Optional[Literal["none", "yaw", "full", "data", "data-then-full", "auto"]] = None,
    units: Optional[Literal["scale-free", "metric"]] = None,
    precision: Optional[Literal["f32", "bf16"]] = None,
    seed: int = 0,
    max_points: int = 50_000_000,
    fine: Optional[bool] = None,
    sensors_at_origin: Optional[bool] = None,
    reverse_check: Optional[bool] = None,
    model: _ModelLike = None,
) -> List[Union[Registration, PcamError]]: ...
def read_point_cloud(path: _PathLike) -> npt.NDArray[np.float64]: ...
def write_point_cloud(path: _PathLike, points: npt.ArrayLike) -> None: ...
def evaluate(
    estimated: Union[_MatrixLike, Sequence[_MatrixLike]],
    ground_truth: Union[npt.ArrayLike, Sequence[npt.ArrayLike]],
    rot_threshold: float = 15.0,
    trans_threshold: float = 0.3,
) -> _Evaluation: ...
def has_bundled_model() -> bool: ...
def cli_main(argv: List[str]) -> int: ...
def _synthetic_model_bytes(seed: int) -> bytes: ...
def _panic_for_test(message: str) -> None: ...
def _read_pairs(
    path: _PathLike, fragments: Optional[_PathLike] = None
) -> List[Tuple[str, str, str, Optional[List[List[float]]]]]: ...

def _presets() -> Dict[str, Dict[str, Any]]: ...

_EXCEPTION_NAMES: List[str]
_CORE_VARIANTS: List[str]
_SETTING_VALUES: Dict[str, List[str]]

def _core_error_for_test(variant: str) -> Tuple[PcamError, str]: ...

#: The keyword options of register, register_many and Model.register: {name: default}.
_OPTION_DEFAULTS: Dict[str, Any]

def _batch_settings_record(
    config: Optional[str] = None,
    *,
    voxel: Optional[float] = None,
    num_points: Optional[int] = None,
    map: Optional[_MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[_RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: Optional[bool] = None,
    rotation_search: Optional[Literal["none", "yaw", "full", "data", "data-then-full", "auto"]] = None,
    units: Optional[Literal["scale-free", "metric"]] = None,
    precision: Optional[Literal["f32", "bf16"]] = None,
    seed: int = 0,
    max_points: int = 50_000_000,
    fine: Optional[bool] = None,
    sensors_at_origin: Optional[bool] = None,
    reverse_check: Optional[bool] = None,
) -> Dict[str, Any]: ...
def _write_text_atomic(
    path: _PathLike, text: str, before_rename: Optional[Callable[[], None]] = None
) -> None: ...
#: A pair of a BatchPlan: (name, source, target, gt: a row-major 4x4 or None).
_BatchPair = Tuple[str, str, str, Optional[Sequence[Sequence[float]]]]

@final
class BatchPlan:
    """The plan of a batch (the core's, that of ``pcam batch``): one entry per pair, the pairs to
    run (an earlier valid result is kept unless ``force``), how a finished pair is recorded, and
    the summary. ``fields``: the runner's own fields of every entry, with their first values."""

    def __new__(
        cls,
        pairs: Sequence[_BatchPair],
        out_dir: _PathLike,
        *,
        force: bool = False,
        fields: Optional[Dict[str, Any]] = None,
    ) -> "BatchPlan": ...
    def __len__(self) -> int: ...
    @property
    def todo(self) -> List[str]: ...
    def entry(self, name: str) -> Dict[str, Any]: ...
    def set_fields(self, name: str, **fields: Any) -> None: ...
    def record_ok(self, name: str, *, time_s: float, reliable: Optional[bool],
                  reliability_codes: Optional[List[str]] = None) -> None: ...
    def record_failed(self, name: str, *, error: str, time_s: Optional[float]) -> str: ...
    def valid_result(self, name: str) -> Optional[float]: ...
    def remove_stale_temporaries(self) -> None: ...
    def counts(self) -> Dict[str, int]: ...
    def summary(
        self,
        *,
        pairs_file: str,
        out_dir: str,
        complete: bool,
        jobs: int,
        threads_per_job: int,
        elapsed_s: float,
        model: Model,
        settings: Dict[str, Any],
        executor: Optional[Dict[str, Any]] = None,
    ) -> Dict[str, Any]: ...
