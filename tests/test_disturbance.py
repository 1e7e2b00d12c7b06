import jax.numpy as jnp
import numpy as np
import pytest

from ehajax import Disturbance, PlantParams, Scenario, SimConfig, place, simulate

_Q = np.sqrt(3.0 * (2 * 28 - 35))
SETPOINT = jnp.array([_Q, _Q, 21.0])  # Chen equilibrium: a constant set-point


def test_force_is_M_plus_step_plus_sine():
    d = Disturbance(step=50.0, step_time=0.2, sine=10.0, freq=2.0, phase=0.3)
    t = np.array([0.0, 0.1, 0.2, 0.35])
    want = 300.0 + 50.0 * (t >= 0.2) + 10.0 * np.sin(2 * np.pi * 2.0 * t + 0.3)
    np.testing.assert_allclose(np.asarray(d.force(jnp.asarray(t), 300.0)), want, rtol=1e-12)


@pytest.mark.parametrize("bad", [dict(step_time=-1.0), dict(freq=-2.0), dict(step=np.inf)])
def test_bad_disturbance_raises(bad):
    with pytest.raises(ValueError, match="Disturbance"):
        Disturbance(**bad)


def test_step_at_zero_equals_larger_constant_M():
    """A step of A at t = 0 is the constant disturbance M + A (the same plant, bit for bit in f64)."""
    g = place(np.array([-20.0, -25.0, -30.0]), PlantParams(), switch="tanh", phi=1e3)
    cfg = SimConfig(T=0.05, dt=1e-5, control_every=10, friction="hard", dtype="float64")
    a = simulate(g, Scenario(chen0=SETPOINT, plant=PlantParams(M=100.0), disturbance=Disturbance(step=200.0)), cfg)
    b = simulate(g, Scenario(chen0=SETPOINT, plant=PlantParams(M=300.0)), cfg)
    np.testing.assert_allclose(float(a.metrics.mse), float(b.metrics.mse), rtol=1e-12)


def test_integral_action_rejects_a_step_but_not_a_sinusoid():
    """A step in M is a new constant: z0 absorbs it and the error returns to zero.  A
    sinusoid keeps the error oscillating at its frequency (the unmatched case of §V)."""
    p = PlantParams(M=0.0)
    g = place(np.array([-10.0, -12.0, -14.0]), p, switch="tanh", phi=1e3)
    cfg = SimConfig(T=3.0, dt=1e-5, dtype="float64", record_every=100)

    def err(d):
        tr = simulate(g, Scenario(chen0=SETPOINT, plant=p, disturbance=d), cfg).trajectory
        return np.asarray(tr.t), np.abs(np.asarray(tr.x[:, 0] - tr.ref[:, 0]))

    t, e = err(Disturbance(step=300.0, step_time=1.0))
    before = e[(t >= 0.8) & (t < 1.0)].mean()  # settled on the set-point
    just_after = e[(t >= 1.0) & (t < 1.5)].mean()
    assert just_after > 100 * before  # the step pushes the piston off
    assert e[t >= 2.5].mean() < 0.002 * just_after  # and integral action brings it back
    t, e = err(Disturbance(sine=300.0, freq=1.0))
    assert e[t >= 2.5].mean() > 0.5 * e[(t >= 1.0) & (t < 1.5)].mean()  # a standing oscillation


def test_rotation_advances_the_sinusoid_in_float32():
    """Ten rotations of the phasor from its anchor (one controller period of the loop) add only
    float32 rounding to the sine of the anchor's phase advanced exactly."""
    d = Disturbance(sine=100.0, freq=40.0, phase=0.7)
    d32 = Disturbance(sine=jnp.float32(100.0), freq=jnp.float32(40.0), phase=jnp.float32(0.7))
    dt = 1e-5
    w = d32.rotation(jnp.float32(dt))
    assert w.dtype == jnp.complex64
    t0 = 0.123
    th = d32.angle(jnp.float32(t0))
    z = d32.phasor(jnp.float32(t0))
    for i in range(1, 11):
        z = z * w  # the loop's own step
        # from the float32 anchor phase on, the rotation itself adds float32 rounding only
        want = np.sin(float(th) + i * 2 * np.pi * 40.0 * dt)
        assert abs(float(jnp.imag(z)) - want) < 1e-6
    assert complex(d.rotation(dt)) == pytest.approx(np.exp(2j * np.pi * 40 * dt), rel=1e-12)
    assert complex(d.phasor(0.3)) == pytest.approx(np.exp(1j * (2 * np.pi * 40 * 0.3 + 0.7)), rel=1e-12)


@pytest.mark.parametrize("freq", [0.5, 2.0, 8.0, 40.0])
def test_the_carried_sinusoid_stays_within_float32_rounding_of_the_exact_one(freq):
    """The loop's sinusoid in float32 over 1 s at 10 kHz (dt = 1e-5 s): its phasor rotated
    through each period's steps, carried on and renormalised, re-anchored exactly every
    ANCHOR_PERIODS periods (``ehajax.loop._anchor``, as the loop calls it, one step before the
    period's first midpoint).  Against the float64 sine at each step's midpoint its error stays
    within 2.5x (+2e-6 of the amplitude) that of an exact float32 phasor at every period, the
    scheme before, whose phase 2π·f·t is itself rounded (8.8e-7 and 4.2e-7 at 0.5 Hz, 1.6e-5
    and 1.1e-5 at 40 Hz here).  Carried without re-anchoring or renormalising, it drifted to
    3.1e-5-6.5e-4."""
    import jax

    from ehajax.loop import ANCHOR_PERIODS, _anchor

    dt, every, n_periods = 1e-5, 10, 10_000
    d = Disturbance(sine=jnp.float32(1.0), freq=jnp.float32(freq), phase=jnp.float32(0.7))
    w = d.rotation(jnp.float32(dt))
    t = (np.arange(n_periods * every) + 0.5) * dt

    def error(anchor):
        def period(z, j):
            z = anchor(d, z, j, ((j * every).astype(jnp.float32) - 0.5) * jnp.float32(dt))
            return jax.lax.scan(lambda z, _: (z * w, jnp.imag(z * w)), z, None, every)

        _, sines = jax.jit(lambda: jax.lax.scan(period, d.phasor(jnp.float32(-0.5 * dt)), jnp.arange(n_periods)))()
        return np.abs(np.asarray(sines, np.float64).ravel() - np.sin(2 * np.pi * freq * t + 0.7)).max()

    assert ANCHOR_PERIODS > 1  # the carried branch runs
    assert error(_anchor) < 2.5 * error(lambda d, z, j, t: d.phasor(t)) + 2e-6
    # renormalising puts a phasor back on the unit circle to float32 rounding, its phase kept
    z = Disturbance.renormalize(jnp.complex64(complex(0.6, 0.8) * 1.001))
    assert abs(abs(complex(z)) - 1) < 1e-6 and np.angle(complex(z)) == pytest.approx(np.angle(0.6 + 0.8j), abs=1e-7)
