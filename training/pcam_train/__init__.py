"""PyTorch reference of the PCAM network (Cao et al., ICCV 2021) for the pcam Rust port.

Modules: ``model`` (PoseEstimator, knn), ``synthetic`` (deterministic weights),
``convert`` (checkpoint -> safetensors), ``parity`` (parity vectors for the Rust tests).
"""

from .model import PoseEstimator, knn  # noqa: F401

__version__ = "0.1.0"
