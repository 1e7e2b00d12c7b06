"""Frozen dataclasses registered as JAX pytrees, with validation that tolerates tracers.

JAX rebuilds a registered dataclass through its constructor (``cls(**fields)``) on every
unflatten, so ``__post_init__`` sees tracers, batched arrays and placeholder objects as well
as user input.  :func:`concrete` returns a float numpy array for values that can be checked
and ``None`` for everything else, so validation runs on user input and is skipped inside
transformations.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

__all__ = ["pytree_dataclass", "static_field", "concrete", "require"]


def static_field(**kwargs):
    """A dataclass field that is pytree metadata (hashable, static under jit), not a leaf."""
    metadata = dict(kwargs.pop("metadata", {}), static=True)
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass and register it with ``jax.tree_util.register_dataclass``.

    Fields made with :func:`static_field` are metadata; all others are data leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def concrete(value):
    """``value`` as a float64 numpy array when it is concrete numeric data, else ``None``."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except Exception:  # placeholders JAX passes through unflatten, object leaves, ...
        return None


def require(obj, name: str, predicate, what: str) -> None:
    """Raise ``ValueError`` unless ``predicate`` holds for every element of field ``name``.

    Non-finite values are always rejected.  Skipped when the field is not concrete.
    """
    v = concrete(getattr(obj, name))
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{type(obj).__name__}.{name} must be finite, got {_show(v)}")
    if not np.all(predicate(v)):
        raise ValueError(f"{type(obj).__name__}.{name} must be {what}, got {_show(v)}")


def _show(v: np.ndarray) -> str:
    return repr(v.item()) if v.size == 1 else np.array2string(v, threshold=6)
