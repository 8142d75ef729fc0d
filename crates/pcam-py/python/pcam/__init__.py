"""PCAM rigid point-cloud registration (Cao, Puy, Boulch, Marlet, ICCV 2021), in Rust.

Register two clouds::

    import numpy as np
    import pcam

    reg = pcam.register("bun000.ply", "bun045.ply")        # paths, or (N, 3) arrays
    T = reg.target_from_source                              # 4x4 float64, p_tgt = R p_src + t

Every transform is ``target_from_source``: ``p_target = R @ p_source + t``, a row-major 4x4
float64 matrix ``[R t; 0 0 0 1]``.

Inputs are (N, 3) float32 or float64 numpy arrays, in any memory layout (C or Fortran order,
strided views), or paths to point-cloud files. With Open3D, pass ``np.asarray(pcd.points)``.

Weights: ``model=None`` uses the model bundled at build time (:meth:`Model.default`); pass
``model=pcam.Model.load("weights.safetensors")`` (or a path) otherwise. Load a model once and
reuse it: the network is immutable and thread-safe.

The computations release the GIL: Python threads can register in parallel, and
:func:`register_many` runs many pairs at once on a Rayon pool.

Errors derive from :class:`PcamError` (one subclass per failure kind; the input and option errors
are also ``ValueError`` and :class:`FileReadError` is an ``OSError``). A wrong array dtype raises
``TypeError`` and a wrong shape ``ValueError``.
"""

from ._pcam import (
    CONVENTION,
    NUM_NEIGHBORS,
    CancelledError,
    InvalidBatchError,
    DegenerateGeometryError,
    EmptyCloudError,
    FileReadError,
    InternalError,
    InvalidOptionError,
    InvalidWeightsError,
    MalformedFileError,
    Model,
    ModelNotFoundError,
    NoConfidentMatchesError,
    NonFiniteCoordinateError,
    OnnxError,
    PcamError,
    Registration,
    SafetensorsError,
    TooFewPointsError,
    TooManyPointsError,
    UnsupportedFormatError,
    __version__,
    evaluate,
    has_bundled_model,
    read_point_cloud,
    register,
    register_many,
    write_point_cloud,
)

__all__ = [
    "CONVENTION",
    "NUM_NEIGHBORS",
    "CancelledError",
    "InvalidBatchError",
    "DegenerateGeometryError",
    "EmptyCloudError",
    "FileReadError",
    "InternalError",
    "InvalidOptionError",
    "InvalidWeightsError",
    "MalformedFileError",
    "Model",
    "ModelNotFoundError",
    "NoConfidentMatchesError",
    "NonFiniteCoordinateError",
    "OnnxError",
    "PcamError",
    "Registration",
    "SafetensorsError",
    "TooFewPointsError",
    "TooManyPointsError",
    "UnsupportedFormatError",
    "__version__",
    "evaluate",
    "has_bundled_model",
    "read_point_cloud",
    "register",
    "register_many",
    "write_point_cloud",
]
