"""The outside references: plain NumPy RK4 and SciPy RK45 agree with ehajax on the same loop."""

import jax.numpy as jnp
import numpy as np
import pytest

import ehajax as eh
from tuning.baselines import numpy_rk4, scipy_rk45

G = eh.paper_placed_gains(switch="tanh", phi=1e3)
X = eh.sample_segments(3, seed=5)
AX = np.arange(3)


def _ours(T, dt=1e-5):
    cfg = eh.SimConfig(T=T, dt=dt, friction="smooth", u_max=0.01, dtype="float64")
    return np.asarray(eh.simulate_batch(G, eh.Scenario(chen0=jnp.asarray(X), axis=jnp.asarray(AX)), cfg).metrics.rms_error)


def test_numpy_rk4_matches_ehajax():
    assert numpy_rk4(G, X, AX, 0.01, 1e-5) == pytest.approx(_ours(0.01), rel=1e-9)


def test_reference_derivatives_match_analytic_jacobian_form():
    from tuning.baselines import _reference

    for i in range(3):
        ours = np.asarray(eh.reference_derivatives(jnp.asarray(X[i]), i))
        assert ours == pytest.approx(_reference(X[i][:, None], AX[i : i + 1], eh.ChenParams())[:, 0], rel=1e-12, abs=1e-15)


def test_scipy_rk45_close_to_ehajax():
    # continuous-time law inside RK45 vs the law held over 1e-5 s steps, RMS over samples
    rms, nfev = scipy_rk45(G, X[0], 0, 0.02)
    assert rms == pytest.approx(_ours(0.02)[0], rel=0.05)
    assert nfev > 100
