"""Time-varying disturbance force: a step and a sinusoid on top of the constant M of eq (3).

The paper treats a constant M, which the integral state z0 of (17) rejects, and leaves the
time-varying (unmatched) case for future work; this adds it to the plant only.  The controller
never sees the disturbance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._tree import pytree_dataclass, require

__all__ = ["Disturbance"]


@pytree_dataclass
class Disturbance:
    """``M(t) = M + step·[t ≥ step_time] + sine·sin(2π·freq·t + phase)`` [N], acting like M in (3).

    Every field is a leaf: shape () for one scenario, (B,) for a batch.

    Attributes:
        step: step amplitude [N] (0 for none).
        step_time: time of the step [s].
        sine: sinusoid amplitude [N] (0 for none).
        freq: sinusoid frequency [Hz].
        phase: sinusoid phase at t = 0 [rad].
    """

    step: float = 0.0
    step_time: float = 0.0
    sine: float = 0.0
    freq: float = 1.0
    phase: float = 0.0

    def __post_init__(self):
        for name in ("step", "sine", "phase"):
            require(self, name, lambda v: np.ones_like(v, bool), "finite")
        require(self, "step_time", lambda v: v >= 0, ">= 0")
        require(self, "freq", lambda v: v >= 0, ">= 0")

    def force(self, t, M, sin=None):
        """M(t) [N] at time t [s] given the constant part M [N]; ``sin``, if given, is the
        sinusoid's sin(2π·freq·t + phase) already known (see :meth:`rotation`)."""
        step = jnp.where(t >= self.step_time, self.step, jnp.zeros_like(self.step))
        return M + step + self.sine * (jnp.sin(self.angle(t)) if sin is None else sin)

    def angle(self, t):
        """The sinusoid's phase 2π·freq·t + phase [rad] at time t [s]."""
        return 2 * jnp.pi * self.freq * t + self.phase

    def sincos(self, t):
        """(sin, cos) of the sinusoid's phase at time t [s]."""
        a = self.angle(t)
        return jnp.sin(a), jnp.cos(a)

    @staticmethod
    def rotate(sincos, rot):
        """(sin, cos) of a phase advanced by δ, from the rotation ``rot`` = (cos δ, sin δ) of
        :meth:`rotation`: sin(θ + δ) = sin θ·cos δ + cos θ·sin δ, cos(θ + δ) = cos θ·cos δ −
        sin θ·sin δ."""
        s, c = sincos
        return s * rot[0] + c * rot[1], c * rot[0] - s * rot[1]

    @staticmethod
    def renormalize(sincos):
        """(sin, cos) scaled back to unit length.  A rotation rounded to the dtype is not quite
        one (in float32 cos δ rounds to 1 for δ below 2.4e-4 rad: below 3.9 Hz at 1e-5 s), so
        carried ones would drift in amplitude; the phase's rounding still random-walks."""
        s, c = sincos
        r = jax.lax.rsqrt(s * s + c * c)
        return s * r, c * r

    def rotation(self, dt):
        """(cos δ, sin δ) of the sinusoid's phase advance δ = 2π·freq·dt over a step dt [s].

        On a uniform time grid (sin, cos) of the phase advance by a rotation,
        sin(θ + δ) = sin θ·cos δ + cos θ·sin δ and cos(θ + δ) = cos θ·cos δ − sin θ·sin δ:
        six products and sums per step instead of a sine.  The closed loop carries (sin, cos)
        from period to period too and re-anchors it with an exact sine and cosine every
        ``ehajax.loop.ANCHOR_PERIODS`` controller periods, so rounding cannot build up.
        """
        d = 2 * jnp.pi * self.freq * dt
        return jnp.cos(d), jnp.sin(d)
