"""Transform models plugged into the one EM engine, and their registry."""

from .affine import Affine, AffineParams
from .base import TransformModel, TransformSpec
from .geodesic import GeodesicFitted, GeodesicNonrigid, GeodesicRigidNonrigid
from .nonrigid import Nonrigid, NonrigidFitted, NonrigidParams
from .rigid import Rigid, RigidParams
from .rigid_nonrigid import RigidNonrigid, RigidNonrigidFitted, RigidNonrigidParams
from .shape_prior import ShapePrior, ShapePriorData, ShapePriorFitted, ShapePriorParams

__all__ = ["TransformModel", "TransformSpec", "Nonrigid", "NonrigidParams", "NonrigidFitted",
           "Rigid", "RigidParams", "Affine", "AffineParams", "RigidNonrigid",
           "RigidNonrigidParams", "RigidNonrigidFitted", "ShapePrior", "ShapePriorParams",
           "ShapePriorFitted", "ShapePriorData", "GeodesicNonrigid", "GeodesicFitted",
           "GeodesicRigidNonrigid",
           "TRANSFORM_MODELS", "SAVED_MODELS",
           "make_transform", "transform_class"]

#: every transform ``register(transform=...)`` accepts, by name (the command line's choices, the
#: models a saved result is rebuilt from and the tests' tables all read this)
TRANSFORM_MODELS: dict[str, type[TransformModel]] = {
    c.name: c for c in (Nonrigid, Rigid, Affine, RigidNonrigid)}

#: every model a saved result may hold: the named ones and those ``register`` builds from an
#: object (a shape model's prior, a :class:`TransformSpec`; the non-rigid model with a
#: geodesic kernel, ``register(kernel=GeodesicKernel(...))``, and the joint model with one)
SAVED_MODELS: dict[str, type[TransformModel]] = {
    **TRANSFORM_MODELS, ShapePrior.name: ShapePrior, GeodesicNonrigid.name: GeodesicNonrigid,
    GeodesicRigidNonrigid.name: GeodesicRigidNonrigid}


def transform_class(name) -> type[TransformModel]:
    """The model class registered as ``name`` (or a model's own class); ``ValueError`` naming
    the choices otherwise."""
    if isinstance(name, TransformModel):
        return type(name)
    try:
        return TRANSFORM_MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"transform: must be one of {tuple(TRANSFORM_MODELS)} or a "
                         f"TransformSpec (e.g. shape_model.ShapeModelTransform), "
                         f"got {name!r}") from None


def make_transform(name: str, *, low_rank=None, scale: bool = True) -> TransformModel:
    """Build the transform model for ``register``'s ``transform`` option (a model passes)."""
    if isinstance(name, TransformModel):
        return name
    return transform_class(name).build(low_rank=low_rank, scale=scale)
