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
        sinusoid's sin(2π·freq·t + phase) already known (see :meth:`phasor`)."""
        step = jnp.where(t >= self.step_time, self.step, jnp.zeros_like(self.step))
        return M + step + self.sine * (jnp.sin(self.angle(t)) if sin is None else sin)

    def angle(self, t):
        """The sinusoid's phase 2π·freq·t + phase [rad] at time t [s]."""
        return 2 * jnp.pi * self.freq * t + self.phase

    def phasor(self, t):
        """e^(iθ) = cos θ + i·sin θ of the sinusoid's phase θ at time t [s], complex (complex64
        for float32 fields); its imaginary part is the sine :meth:`force` takes."""
        a = self.angle(t)
        return jax.lax.complex(jnp.cos(a), jnp.sin(a))

    def rotation(self, dt):
        """e^(iδ) of the sinusoid's phase advance δ = 2π·freq·dt over a step dt [s], complex.

        On a uniform time grid the phasor advances by one complex product per step,
        e^(i(θ + δ)) = e^(iθ)·e^(iδ): six products and sums instead of a sine.  The closed loop
        carries the phasor from period to period too, renormalised (:meth:`renormalize`), and
        re-anchors it with an exact sine and cosine every ``ehajax.loop.ANCHOR_PERIODS``
        controller periods, so rounding cannot build up.  One complex array rather than a
        (sin, cos) pair: XLA:CPU updates it in place in one kernel, where the pair took two
        kernels and two copies per plant step (a kernel cannot write two arrays).
        """
        d = 2 * jnp.pi * self.freq * dt
        return jax.lax.complex(jnp.cos(d), jnp.sin(d))

    @staticmethod
    def renormalize(z):
        """The phasor z scaled back to unit modulus.  A rotation rounded to the dtype is not
        quite one (in float32 cos δ rounds to 1 for δ below 2.4e-4 rad: below 3.9 Hz at 1e-5 s),
        so carried ones would drift in amplitude; the phase's rounding still random-walks."""
        # 1/|z| with XLA's complex abs, not rsqrt(re² + im²): XLA:CPU's rsqrt is not correctly
        # rounded, and which values it rounded off changed with the batch size of the call, so a
        # trajectory's result depended on how many shared its device (one device against two)
        r = 1.0 / jnp.abs(z)
        return jax.lax.complex(jnp.real(z) * r, jnp.imag(z) * r)
