"""Type stubs of the extension module ``pcam._pcam`` (re-exported by ``pcam``)."""

import os
from typing import Any, Dict, List, Literal, Optional, Sequence, Tuple, TypedDict, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str
CONVENTION: str
NUM_NEIGHBORS: int

PathLike = Union[str, "os.PathLike[str]"]
#: An (N, 3) float32 / float64 array (any layout), an array-like numpy converts to one, or a path.
CloudLike = Union[npt.ArrayLike, PathLike]
MapName = Literal["soft", "sparse"]
RefineName = Literal["none", "icp", "icp-plane", "opt"]
ModelLike = Union["Model", PathLike, None]
MatrixLike = Union[npt.ArrayLike, "Registration"]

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
class InternalError(PcamError, RuntimeError): ...

class PointCounts(TypedDict):
    input: int
    voxelized: int
    sampled: int

class PairMetrics(TypedDict):
    re: float
    te: float
    success: bool

class Evaluation(TypedDict):
    recall: float
    re_all: float
    te_all: float
    re: Optional[float]
    te: Optional[float]
    num_pairs: int
    num_success: int
    rot_threshold: float
    trans_threshold: float
    pairs: List[PairMetrics]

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
    def map(self) -> MapName: ...
    @property
    def refinement(self) -> RefineName: ...
    @property
    def planar_warning(self) -> bool: ...
    @property
    def source_counts(self) -> PointCounts: ...
    @property
    def target_counts(self) -> PointCounts: ...
    @property
    def model_name(self) -> str: ...
    @property
    def seed(self) -> int: ...
    def to_dict(self) -> Dict[str, Any]: ...
    def to_json(self, indent: Optional[int] = 2) -> str: ...

class Model:
    """A PCAM network loaded from safetensors weights; immutable and thread-safe."""

    @staticmethod
    def load(path: PathLike) -> "Model": ...
    @staticmethod
    def from_bytes(data: bytes, name: str = "<bytes>") -> "Model": ...
    @staticmethod
    def default() -> "Model": ...
    @property
    def name(self) -> str: ...
    @property
    def default_map(self) -> MapName: ...
    @property
    def metadata(self) -> Dict[str, str]: ...
    @property
    def sha256(self) -> str: ...
    @property
    def origin(self) -> str: ...
    def register(
        self,
        source: CloudLike,
        target: CloudLike,
        *,
        voxel: Optional[float] = None,
        num_points: int = 4096,
        map: Optional[MapName] = None,
        threshold: Optional[float] = None,
        top_n: Optional[int] = None,
        refine: Optional[RefineName] = None,
        icp_distance: Optional[float] = None,
        fitness_distance: Optional[float] = None,
        safeguard: Optional[float] = None,
        center: bool = False,
        seed: int = 0,
        max_points: int = 50_000_000,
    ) -> Registration: ...

def register(
    source: CloudLike,
    target: CloudLike,
    *,
    voxel: Optional[float] = None,
    num_points: int = 4096,
    map: Optional[MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: bool = False,
    seed: int = 0,
    max_points: int = 50_000_000,
    model: ModelLike = None,
) -> Registration: ...
@overload
def register_many(
    pairs: Sequence[Tuple[CloudLike, CloudLike]],
    *,
    threads: Optional[int] = None,
    return_exceptions: Literal[False] = False,
    voxel: Optional[float] = None,
    num_points: int = 4096,
    map: Optional[MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: bool = False,
    seed: int = 0,
    max_points: int = 50_000_000,
    model: ModelLike = None,
) -> List[Registration]: ...
@overload
def register_many(
    pairs: Sequence[Tuple[CloudLike, CloudLike]],
    *,
    threads: Optional[int] = None,
    return_exceptions: bool,
    voxel: Optional[float] = None,
    num_points: int = 4096,
    map: Optional[MapName] = None,
    threshold: Optional[float] = None,
    top_n: Optional[int] = None,
    refine: Optional[RefineName] = None,
    icp_distance: Optional[float] = None,
    fitness_distance: Optional[float] = None,
    safeguard: Optional[float] = None,
    center: bool = False,
    seed: int = 0,
    max_points: int = 50_000_000,
    model: ModelLike = None,
) -> List[Union[Registration, PcamError]]: ...
def read_point_cloud(path: PathLike) -> npt.NDArray[np.float64]: ...
def evaluate(
    estimated: Union[MatrixLike, Sequence[MatrixLike]],
    ground_truth: Union[npt.ArrayLike, Sequence[npt.ArrayLike]],
    rot_threshold: float = 15.0,
    trans_threshold: float = 0.3,
) -> Evaluation: ...
def has_bundled_model() -> bool: ...
def _synthetic_model_bytes(seed: int) -> bytes: ...
def _panic_for_test(message: str) -> None: ...

_EXCEPTION_NAMES: List[str]
