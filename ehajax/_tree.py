"""Frozen dataclasses registered as JAX pytrees, validated when a user constructs them.

``jax.tree_util.register_dataclass`` rebuilds a node through its constructor, so validation
in ``__post_init__`` would also run on cotangents (``jax.grad`` of a loss w.r.t. ``Gains``
returns a ``Gains`` of gradients, which may well be negative) and on placeholders.  We
register the same flatten (data fields as children, static fields as aux data) but rebuild
without calling ``__init__``: validation runs exactly when user code constructs an object.
:func:`concrete` lets validation skip values that are traced (a user building ``Gains``
inside ``jit``).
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
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data]
        return children, tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten)
    return cls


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
