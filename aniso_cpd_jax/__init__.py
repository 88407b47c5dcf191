"""aniso_cpd_jax: Coherent Point Drift with an anisotropic noise model, in JAX.

Usage, with X (N, d) the fixed points and Y (M, d) the moving ones::

    import aniso_cpd_jax as acpd
    res = acpd.register(X, Y)
    res.moved, res.cov, res.transform(Z)
"""

from .api import NOISES, ORDERS, TRANSFORMS, register
from .batch import BatchResult, register_batch, register_batch_distributed
from .cache import enable_compile_cache
from .em import STATUS_MAX_ITER, STATUS_NONFINITE, STATUS_OK
from .estep import EStats, estep
from .geodesic import GeodesicKernel
from .io import PointFileError, load_mesh, load_points, save_points
from .options import Downsample, EStep, Landmarks, Starts
from .result import RegistrationResult, load_result, save_result
from .surface import surface_covariances

__version__ = "0.1.0"

__all__ = [
    "GeodesicKernel",
    "load_mesh",
    "register",
    "RegistrationResult",
    "register_batch",
    "register_batch_distributed",
    "Starts",
    "Downsample",
    "EStep",
    "Landmarks",
    "enable_compile_cache",
    "load_points",
    "save_points",
    "load_result",
    "save_result",
    "PointFileError",
    "BatchResult",
    "EStats",
    "estep",
    "surface_covariances",
    "TRANSFORMS",
    "NOISES",
    "ORDERS",
    "STATUS_OK",
    "STATUS_MAX_ITER",
    "STATUS_NONFINITE",
]
