"""When is a pathwise gradient through the sampled loop worth anything?

A forward tangent ``δy(t) = ∂y(t)/∂θ · δθ`` obeys ``δy_{k+1} = A_k δy_k + B_k δθ`` with ``A_k``
the Jacobian of one plant step of the closed loop.  Where the smoothed law (tanh, sat) runs as
a linear feedback inside its boundary layer, the closed loop contracts and the tangent stays
bounded; where the layer is so thin that its slope k4/φ is far above what the sampled loop
tolerates, the loop is a relay limit cycle and the products of ``A_k`` grow exponentially:
the gradient over a 1 s run is then 1e20..1e40 or overflows (``eha check-grad``, issue notes).

:func:`tangent_growth` measures that growth rate [1/s]: the least-squares slope of
log ‖δy(t)‖ over the second half of the run, the tangent taken along a relative change of
every gain (δk/k = 1 for k0..k4 and φ) and the states measured in units of their own RMS along
the run, so the number does not depend on SI scales.  Non-finite tangents give +inf.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .gains import Gains
from .loop import Scenario, SimConfig, batch_in_axes, rollout

__all__ = ["tangent_growth", "SMOOTH_GROWTH"]

#: Growth rates [1/s] above this mark θ as one where pathwise gradients are not to be used (an
#: e-fold every 33 ms is 1e13 over a 1 s run).  Measured on 12 training scenarios (0.5 s, 10 kHz,
#: ±10 mA, smooth friction) at the CEM-tuned gains: φ = 3e4..3e5 gave −22..+17 1/s, φ = 1e4
#: −13..+29 (the edge), φ = 3e3 40..79 or +inf, φ = 1e3 +inf everywhere.
SMOOTH_GROWTH = 30.0

_RECORDS = 32


def _one(gains: Gains, scenario: Scenario, config: SimConfig):
    cfg = config.recording(max(1, config.n_steps // _RECORDS))
    # The data leaves of Gains are exactly k0..k4 and φ, so δθ = θ is the relative direction.
    gains = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.result_type(float)), gains)
    tangent = gains
    traj, dtraj = jax.jvp(lambda g: rollout(g, scenario, cfg).trajectory, (gains,), (tangent,))
    y = jnp.concatenate([traj.x, traj.z0[:, None]], -1)  # (n_rec + 1, 6)
    dy = jnp.concatenate([dtraj.x, dtraj.z0[:, None]], -1)
    scale = jnp.sqrt(jnp.mean(y * y, 0)) + 1e-30
    lognorm = 0.5 * jnp.log(jnp.sum((dy / scale) ** 2, -1) + 1e-300)
    half = traj.t.shape[0] // 2
    t, v = traj.t[half:], lognorm[half:]
    tc = t - jnp.mean(t)
    slope = jnp.sum(tc * (v - jnp.mean(v))) / jnp.sum(tc * tc)
    finite = jnp.all(jnp.isfinite(dy))
    return jnp.where(finite & jnp.isfinite(slope), slope, jnp.inf)


def _batched(gains, scenarios, config):
    return jax.vmap(_one, in_axes=(batch_in_axes(gains), batch_in_axes(scenarios), None))(gains, scenarios, config)


tangent_growth = jax.jit(_batched, static_argnames="config")
tangent_growth.__doc__ = """Growth rate [1/s] of the forward gain tangent, one per scenario of a batch.

Args:
    gains: :class:`Gains` (leaves shared or with the batch axis, as in ``simulate_batch``).
    scenarios: a batched :class:`Scenario` (leading axis B).
    config: the run's :class:`SimConfig` (its T, dt, law sampling and friction).
Returns:
    (B,) array: the slope of log ‖δy‖ over the second half of the run [1/s]; +inf where the
    tangent overflowed.  Above :data:`SMOOTH_GROWTH` pathwise gradients are not informative.
"""
