"""Transform models plugged into the one EM engine."""

from .affine import Affine, AffineParams
from .base import TransformModel
from .nonrigid import Nonrigid, NonrigidFitted, NonrigidParams
from .rigid import Rigid, RigidParams
from .rigid_nonrigid import RigidNonrigid, RigidNonrigidFitted, RigidNonrigidParams

__all__ = ["TransformModel", "Nonrigid", "NonrigidParams", "NonrigidFitted", "Rigid", "RigidParams",
           "Affine", "AffineParams", "RigidNonrigid", "RigidNonrigidParams", "RigidNonrigidFitted",
           "make_transform"]


def make_transform(name: str, *, low_rank=None, **options) -> TransformModel:
    """Build the transform model for ``register``'s ``transform`` option."""
    if name == "nonrigid":
        return Nonrigid(low_rank=low_rank)
    if name == "rigid":
        return Rigid(scale=bool(options.get("scale", True)))
    if name == "affine":
        return Affine()
    if name == "rigid+nonrigid":
        return RigidNonrigid(low_rank=low_rank, scale=bool(options.get("scale", True)))
    raise ValueError(f"transform: unknown transform {name!r}")
