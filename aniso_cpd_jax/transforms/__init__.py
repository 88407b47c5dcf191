"""Transform models plugged into the one EM engine, and their registry."""

from .affine import Affine, AffineParams
from .base import TransformModel
from .nonrigid import Nonrigid, NonrigidFitted, NonrigidParams
from .rigid import Rigid, RigidParams
from .rigid_nonrigid import RigidNonrigid, RigidNonrigidFitted, RigidNonrigidParams

__all__ = ["TransformModel", "Nonrigid", "NonrigidParams", "NonrigidFitted", "Rigid", "RigidParams",
           "Affine", "AffineParams", "RigidNonrigid", "RigidNonrigidParams", "RigidNonrigidFitted",
           "TRANSFORM_MODELS", "make_transform", "transform_class"]

#: every transform ``register(transform=...)`` accepts, by name (the command line's choices, the
#: models a saved result is rebuilt from and the tests' tables all read this)
TRANSFORM_MODELS: dict[str, type[TransformModel]] = {
    c.name: c for c in (Nonrigid, Rigid, Affine, RigidNonrigid)}


def transform_class(name: str) -> type[TransformModel]:
    """The model class registered as ``name``; ``ValueError`` naming the choices otherwise."""
    try:
        return TRANSFORM_MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"transform: must be one of {tuple(TRANSFORM_MODELS)}, "
                         f"got {name!r}") from None


def make_transform(name: str, *, low_rank=None, scale: bool = True) -> TransformModel:
    """Build the transform model for ``register``'s ``transform`` option."""
    return transform_class(name).build(low_rank=low_rank, scale=scale)
