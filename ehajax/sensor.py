"""Measurement noise on the states the digital controller reads (x1..x4).

Each controller sample draws fresh Gaussian noise from a counter-based stream: Threefry-2x32
hashes the counters (sample, 0) and (sample, 1) under the scenario's key, so the noise of a
scenario is a pure function of (key, sample) and does not depend on batch size, chunking or
device layout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32

from ._tree import pytree_dataclass, require

__all__ = ["MeasurementNoise", "N_MEASURED"]

N_MEASURED = 4  # x1 [m], x2 [m/s], x3 [Pa], x4 [m]


@pytree_dataclass
class MeasurementNoise:
    """White Gaussian measurement noise, one standard deviation per measured state.

    Attributes:
        sigma: standard deviations of (x1, x2, x3, x4) [m, m/s, Pa, m], shape (4,) or (B, 4).
        key: raw uint32 PRNG key data, shape (2,) or (B, 2) (e.g. ``[seed, scenario]``).
    """

    sigma: object
    key: object

    def __post_init__(self):
        for name in ("sigma", "key"):  # a tuple would be a pytree of scalars, not one leaf
            if isinstance(getattr(self, name), (list, tuple)):
                object.__setattr__(self, name, np.asarray(getattr(self, name)))
        require(self, "sigma", lambda v: (v >= 0) & (v.shape[-1:] == (N_MEASURED,)), "of shape (..., 4) and >= 0")
        k = np.asarray(self.key) if not isinstance(self.key, jax.core.Tracer) else None
        if k is not None and k.dtype != object and (k.shape[-1:] != (2,) or not np.issubdtype(k.dtype, np.integer)):
            raise ValueError(f"MeasurementNoise.key must be integer key data of shape (..., 2), got {k!r}")

    def sample(self, index):
        """Noise of (x1, x2, x3, x4) at controller sample ``index`` (one scenario), shape (4,).

        Two Threefry blocks give the four 32-bit words (``jax.random.fold_in`` then ``normal``
        would hash five blocks for the same four draws: the loop draws once per controller
        sample, and the saving measured 1.0-1.9 ns of 15-18 per trajectory-step in the sweep's
        scenario, in one process).  Each word's top 24 bits make a uniform on the odd multiples
        of 2^-24 in (-1, 1), symmetric about 0, and ``√2·erf⁻¹`` maps it to a standard normal
        (|z| < 5.4).
        """
        sigma = jnp.asarray(self.sigma)
        j = jnp.asarray(index, jnp.uint32)
        zero = jnp.zeros_like(j)
        # threefry_2x32 pairs word i of the first half with word i of the second: blocks (j, 0), (j, 1)
        bits = threefry_2x32(jnp.asarray(self.key, jnp.uint32), jnp.stack([j, j, zero, zero + 1]))
        u = (bits >> 8).astype(sigma.dtype) * 2.0**-23 - (1 - 2.0**-24)  # exact in float32
        return sigma * (2**0.5 * jax.lax.erf_inv(u))  # a Python float keeps the dtype
