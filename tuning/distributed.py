"""Several processes (hosts) on one sweep: ``jax.distributed`` set-up and host-side exchange.

Every process builds the same host data (samples are a pure function of the seed), places its
own slice on its own devices through a global mesh (:func:`ehajax.shard_batch`), and gets the
whole result back with an all-gather; only process 0 writes files.
"""

from __future__ import annotations

import os

import jax
import numpy as np

__all__ = ["initialize", "is_main", "to_host", "broadcast", "ENV"]

#: Environment variables read when the flags are not given (flags win).
ENV = {"coordinator": "EHAJAX_COORDINATOR", "num_processes": "EHAJAX_NUM_PROCESSES", "process_id": "EHAJAX_PROCESS_ID"}


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               auto: bool = False) -> None:
    """Join a multi-process run; a no-op for a single process.

    Args:
        coordinator: ``host:port`` of process 0 (else ``$EHAJAX_COORDINATOR``).
        num_processes, process_id: else ``$EHAJAX_NUM_PROCESSES`` / ``$EHAJAX_PROCESS_ID``.
        auto: with no coordinator, let JAX detect the cluster (Slurm, Open MPI, ...).
    Must run before JAX computes anything.
    """
    coordinator = coordinator or os.environ.get(ENV["coordinator"])

    def integer(v, name):
        if v is None:
            v = os.environ.get(ENV[name])
        try:
            return None if v is None else int(v)
        except ValueError:
            raise ValueError(f"{ENV[name]} must be an integer, got {v!r}") from None

    n, i = integer(num_processes, "num_processes"), integer(process_id, "process_id")
    if coordinator is None:
        if n is not None or i is not None:
            raise ValueError("--num-processes/--process-id need --coordinator (or $EHAJAX_COORDINATOR)")
        if auto:
            try:
                jax.distributed.initialize()
            except (ValueError, RuntimeError) as e:
                raise ValueError(f"--distributed found no cluster to join ({e}); on one machine give "
                                 "--coordinator, --num-processes and --process-id") from None
        return
    if n is None or i is None:
        raise ValueError("--coordinator needs --num-processes and --process-id (or their EHAJAX_* variables)")
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"need 0 <= process id < process count, got id {i} of {n}")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=n, process_id=i)


def is_main() -> bool:
    """True on process 0 (the one that writes outputs and shows progress)."""
    return jax.process_index() == 0


def to_host(tree):
    """A pytree of (possibly global, sharded) arrays as NumPy arrays, whole on every process."""
    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def broadcast(x: np.ndarray) -> np.ndarray:
    """Process 0's value of ``x`` on every process."""
    if jax.process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(x)))
