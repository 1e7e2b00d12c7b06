"""ehajax.diagnostics: the tangent-growth rate tells a relay-like loop from a smooth one."""

import dataclasses

import numpy as np
import pytest

import ehajax as eh

# Gains a CEM run tuned for a ±10 mA, 10 kHz loop (eigenvalues ≈ −199, −194, −67): with a thin
# layer (φ = 1e3) the smoothed law is a relay limit cycle, with a wide one (φ = 1e5) a linear loop.
TUNED = dict(k0=2583576.284781273, k1=64811.0190876803, k2=446.8677492943961, k3=193.97185474720874,
             k4=188562348.2328888, switch="tanh")
CFG = eh.SimConfig(T=0.2, dt=5e-5, control_every=2, friction="smooth", u_max=0.01)


def _batch():
    import jax.numpy as jnp

    return eh.Scenario(chen0=jnp.asarray(eh.sample_segments(3, seed=0, split="train")), axis=jnp.arange(3),
                       plant=eh.PlantParams(M=jnp.array([0.0, 300.0, 600.0])))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_growth_separates_chattering_from_smooth(dtype):
    cfg = dataclasses.replace(CFG, dtype=dtype)
    chattering = np.asarray(eh.tangent_growth(eh.Gains(phi=1e3, **TUNED), _batch(), cfg))
    smooth = np.asarray(eh.tangent_growth(eh.Gains(phi=1e5, **TUNED), _batch(), cfg))
    assert np.all(chattering > eh.SMOOTH_GROWTH), chattering
    assert np.all(smooth < eh.SMOOTH_GROWTH), smooth


