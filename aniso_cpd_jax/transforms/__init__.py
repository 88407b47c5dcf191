"""Transform models plugged into the one EM engine."""

from .base import TransformModel
from .nonrigid import Nonrigid, NonrigidFitted, NonrigidParams

__all__ = ["TransformModel", "Nonrigid", "NonrigidParams", "NonrigidFitted", "make_transform"]


def make_transform(name: str, *, low_rank=None, **options) -> TransformModel:
    """Build the transform model for ``register``'s ``transform`` option."""
    if name == "nonrigid":
        return Nonrigid(low_rank=low_rank)
    raise ValueError(f"transform: unknown transform {name!r}")
