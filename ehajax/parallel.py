"""Spread a batch of scenarios over devices: the scenario axis sharded on a 1-D mesh.

Every scenario is independent, so the batched loop partitions along the scenario axis with no
communication; only a batch reduction (a mean objective, its gradient) all-reduces.  On a CPU
host, two or more devices come from ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
(set before JAX starts; ``eha`` does it for you), and each runs on its own core.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .loop import batch_in_axes, batch_size

__all__ = ["batch_mesh", "shard_batch", "replicated_like", "BATCH_AXIS"]

BATCH_AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: every device of every process)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (BATCH_AXIS,))


def shard_batch(tree, mesh: Mesh | None = None):
    """Place ``tree`` on ``mesh``: batched leaves split along their first axis, the rest replicated.

    The batch size must be a multiple of the mesh size (see :func:`ehajax.pad_batch`).  With several
    processes (``jax.distributed``), every process passes the same host data.
    """
    mesh = batch_mesh() if mesh is None else mesh
    split = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    whole = NamedSharding(mesh, PartitionSpec())
    n = batch_size(tree)
    if n % mesh.size:
        raise ValueError(f"batch of {n} does not split over {mesh.size} devices; pad_batch it first")
    def place(leaf, ax):
        if leaf is None:  # an absent optional field (x0, noise, ...)
            return None
        # Every process holds the whole (identical) host array and hands each of its devices
        # its slice: the same call builds a global array on one host or across processes.
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, split if ax == 0 else whole, lambda idx: host[idx])

    return jax.tree_util.tree_map(
        place,
        tree,
        batch_in_axes(tree),
        is_leaf=lambda a: a is None,
    )


def replicated_like(tree, batch):
    """``tree`` replicated over the mesh of ``batch`` when ``batch`` is sharded (by
    :func:`shard_batch`), else unchanged.

    A jitted function of a sharded batch returns its unbatched outputs (a parameter vector, an
    optimiser state) replicated over that mesh.  Fed back in, they differ in sharding from a
    host array, so its first and second calls compile twice; with its inputs placed like its
    outputs from the start, a loop of calls compiles once.
    """
    leaves = [a for a in jax.tree_util.tree_leaves(batch) if isinstance(getattr(a, "sharding", None), NamedSharding)]
    if not leaves:
        return tree
    return jax.device_put(tree, NamedSharding(leaves[0].sharding.mesh, PartitionSpec()))
