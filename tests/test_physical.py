"""ehajax/physical.py: the two-chamber plant against (27), its chamber balances, its bounds (float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehajax as eh
from ehajax.physical import (HydraulicParams, centre_state, chamber_volumes, derived, physical_field, relieve)

P = eh.PlantParams()
H = HydraulicParams()
FR = eh.FrictionParams()


def _embed(xp, p=P, h=H):
    """Physical state of a paper state (x1, x2, x3, x4, x5): P1, P2 = (Ps + Pt ± x3)/2."""
    pm = 0.5 * (p.Ps + h.Pt)
    return jnp.stack([xp[0], xp[1], pm + 0.5 * xp[2], pm - 0.5 * xp[2], xp[3], xp[4]])


def _reduced_field(xp, u, spool_sign):
    """(ẋ1, ẋ2, Ṗ1 − Ṗ2, ẋ4, ẋ5) of the physical plant at the embedded state; the spool is
    nudged to the side ``spool_sign`` so the valve's one-sided derivative is taken."""
    xp = xp.at[3].add(spool_sign * 1e-12)
    f = physical_field(_embed(xp), u, P, H, FR, "off")
    return jnp.stack([f[0], f[1], f[2] - f[3], f[4], f[5]])


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_linearisation_at_the_centre_is_the_paper_plant(side):
    x = jnp.zeros(5)
    J_phys = np.asarray(jax.jacfwd(_reduced_field)(x, 0.0, side))
    J_paper = np.asarray(jax.jacfwd(lambda x: eh.simulation_field(x.at[3].add(side * 1e-12), 0.0, P, FR, "off"))(x))
    B_phys = np.asarray(jax.jacfwd(lambda u: _reduced_field(x, u, side))(0.0))
    B_paper = np.asarray(jax.jacfwd(lambda u: eh.simulation_field(x, u, P, FR, "off"))(0.0))
    scale = np.maximum(np.abs(J_paper), 1e-12)
    assert np.all(np.abs(J_phys - J_paper) <= 0.01 * scale + 1e-9 * np.abs(J_paper).max(axis=1, keepdims=True))
    assert B_phys == pytest.approx(B_paper, rel=1e-12)
    # the entries that carry the hydraulics: −α, −β and γ·√Ps (β(Ps/2) is 0.47 % below βe)
    assert J_phys[2, 1] == pytest.approx(-P.alpha, rel=1e-2)
    assert J_phys[2, 2] == pytest.approx(-P.beta, rel=1e-2)
    assert J_phys[2, 3] == pytest.approx(P.gamma * np.sqrt(P.Ps), rel=1e-2)


def _sroot(dp, lam):
    return dp / (abs(dp) + lam) ** 0.5


def _beta(p):
    """The module's β(P) with βe = 1 GPa: βe·P/√(P² + p_cav²), floored."""
    return 1e9 * max(p / np.sqrt(p * p + H.p_cav**2), H.cav_floor)


def test_each_chamber_conserves_mass():
    """V/β(P)·Ṗ + dV/dt = net inflow, with the port flows written out here from the orifice law."""
    rng = np.random.default_rng(0)
    d = derived(P, H)
    for _ in range(50):
        x1, x2 = rng.uniform(-0.09, 0.09), rng.uniform(-0.5, 0.5)
        P1, P2 = rng.uniform(0.05, 1.2, 2) * P.Ps  # some above supply: reverse flow and relief
        x4 = rng.uniform(-0.01, 0.01)
        f = np.asarray(physical_field(jnp.array([x1, x2, P1, P2, x4, 0.0]), 0.0, P, H, FR, "hard"))
        V1, V2 = d["V0"] + P.area * x1, d["V0"] - P.area * x1
        sup, tank = (lambda p: d["kq"] * abs(x4) * _sroot(P.Ps - p, H.dp_lam)), (lambda p: d["kq"] * abs(x4) * _sroot(p - H.Pt, H.dp_lam))
        q1 = sup(P1) if x4 > 0 else -tank(P1)  # into chamber 1
        q2 = sup(P2) if x4 < 0 else -tank(P2)  # into chamber 2
        leak = d["Ctm"] * (P1 - P2)
        relief = lambda p: H.relief * max(p - P.Ps, 0.0)  # noqa: E731
        for V, Pi, dP, dV, net in ((V1, P1, f[2], P.area * x2, q1 - leak - relief(P1)),
                                   (V2, P2, f[3], -P.area * x2, q2 + leak - relief(P2))):
            assert V / _beta(Pi) * dP + dV == pytest.approx(net, rel=1e-9, abs=1e-12 * max(1.0, abs(net)))


def test_reverse_flow_above_supply():
    """A chamber above supply with its port open to supply empties into the supply."""
    x = jnp.array([0.0, 0.0, 1.1 * P.Ps, 0.5 * P.Ps, 0.005, 0.0])
    noflow = physical_field(x.at[4].set(0.0), 0.0, P, H, FR, "off", relief=False)
    f = physical_field(x, 0.0, P, H, FR, "off", relief=False)
    assert float(f[2]) < float(noflow[2]) < 0.0  # the open port adds outflow to the leakage


def test_relief_step_is_exact_and_only_above_supply():
    x1, dt = 0.02, 2e-7  # a partial decay, so P1 − Ps is not lost to rounding at 1e7 Pa
    P1, P2 = relieve(x1, 1.01 * P.Ps, 0.7 * P.Ps, P, H, dt)
    assert float(P2) == 0.7 * P.Ps
    V1 = chamber_volumes(x1, P, H)[0]
    a = _beta(1.01 * P.Ps) * H.relief / float(V1)
    assert float(P1) - P.Ps == pytest.approx(0.01 * P.Ps * np.exp(-a * dt), rel=1e-6)


def test_stroke_must_fit_the_chambers():
    with pytest.raises(ValueError, match="stroke"):
        derived(P, dataclasses.replace(H, stroke=0.2))
    with pytest.raises(ValueError, match="Vt"):
        HydraulicParams(Vt=-1.0)


def test_alpha_sets_the_bulk_modulus_not_the_volumes():
    """A perturbed α is a perturbed βe: the volumes stay, the linearisation still gives −α."""
    assert float(derived(P, H)["beta_e"]) == pytest.approx(1e9, rel=1e-9)
    stiff = dataclasses.replace(P, alpha=2.0 * P.alpha)
    assert float(derived(stiff, H)["beta_e"]) == pytest.approx(2e9, rel=1e-9)
    assert float(derived(stiff, H)["V0"]) == float(derived(P, H)["V0"])
    f = lambda v: physical_field(_embed(jnp.array([0.0, v, 0.0, 0.0, 0.0]), stiff), 0.0, stiff, H, FR, "off")  # noqa: E731
    d = jax.jacfwd(f)(0.0)
    assert float(d[2] - d[3]) == pytest.approx(-stiff.alpha, rel=1e-2)


CLOSED = eh.SimConfig(T=1.0, dt=1e-5, control_every=10, friction="hard", u_max=0.01, plant="physical",
                      dtype="float64")


def test_pressures_and_stroke_stay_bounded_in_the_closed_loop_at_3000_N():
    sc = eh.Scenario(chen0=jnp.asarray(eh.PAPER_CHEN_START), plant=dataclasses.replace(P, M=3000.0))
    r = eh.simulate(eh.paper_placed_gains(), sc, CLOSED.recording(10))
    pr = np.asarray(r.trajectory.pressures)
    m = r.metrics
    assert not bool(m.diverged)
    assert -1e-3 * P.Ps <= float(m.min_chamber_pressure) and float(m.max_chamber_pressure) <= (1 + 1e-3) * P.Ps
    assert pr.min() >= -1e-3 * P.Ps and pr.max() <= (1 + 1e-3) * P.Ps
    assert float(m.max_abs_x1) <= H.stroke + 1e-3
    assert float(m.max_x3_over_Ps) > 0.8  # the load really presses: not a trivially easy case
    x = np.asarray(r.trajectory.x)
    assert np.allclose(x[:, 2], pr[:, 0] - pr[:, 1])  # the trajectory's x3 is P1 − P2


def test_pressures_and_stroke_stay_bounded_under_random_currents():
    """Open loop: random currents held 1 ms each, M = 3000 N, hard friction, 1 s, RK4 + relief
    step as in the loop; every step's pressures in [0, Ps] (to 1e-3 Ps), |x1| ≤ stroke + 1 mm."""
    p, dt, n = dataclasses.replace(P, M=3000.0), 1e-5, 100_000
    us = jnp.asarray(np.repeat(np.random.default_rng(1).uniform(-0.01, 0.01, n // 100), 100))

    def step(x, u):
        f = lambda x: physical_field(x, u, p, H, FR, "hard", relief=False)  # noqa: E731
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        P1, P2 = relieve(x[0], x[2], x[3], p, H, dt)
        x = x.at[2].set(P1).at[3].set(P2)
        return x, x

    _, xs = jax.jit(lambda x0: jax.lax.scan(step, x0, us))(jnp.asarray(centre_state(p, H), jnp.float64))
    xs = np.asarray(xs)
    assert np.isfinite(xs).all()
    assert xs[:, 2:4].min() >= -1e-3 * p.Ps and xs[:, 2:4].max() <= (1 + 1e-3) * p.Ps
    assert np.abs(xs[:, 0]).max() <= H.stroke + 1e-3
    assert np.abs(xs[:, 0]).max() > H.stroke - 1e-3  # it did hit a stop
    assert xs[:, 2:4].min() < 0.01 * p.Ps  # and a chamber did cavitate


def test_float32_matches_float64_on_a_nominal_run():
    sc = eh.Scenario(chen0=jnp.asarray(eh.PAPER_CHEN_START))
    m64 = eh.simulate(eh.paper_placed_gains(), sc, CLOSED).metrics
    m32 = eh.simulate(eh.paper_placed_gains(), sc, dataclasses.replace(CLOSED, dtype="float32")).metrics
    for k in ("rms_error", "max_error", "u_rms", "max_x3_over_Ps", "max_abs_x1", "min_chamber_pressure",
              "max_chamber_pressure"):
        assert float(getattr(m32, k)) == pytest.approx(float(getattr(m64, k)), rel=1e-2), k


def test_physical_plant_tracks_like_the_paper_plant_near_the_centre():
    """At M = 300 N the nominal run stays near the centre, where the plants agree to first order."""
    sc = eh.Scenario(chen0=jnp.asarray(eh.PAPER_CHEN_START))
    phys = eh.simulate(eh.paper_placed_gains(), sc, CLOSED).metrics
    paper = eh.simulate(eh.paper_placed_gains(), sc, dataclasses.replace(CLOSED, plant="paper")).metrics
    assert float(phys.rms_error) == pytest.approx(float(paper.rms_error), rel=0.1)
    assert paper.min_chamber_pressure is None and float(paper.max_abs_x1) > 0


def test_x0_must_match_the_plant():
    sc = eh.Scenario(chen0=jnp.asarray(eh.PAPER_CHEN_START), x0=jnp.zeros(5))
    with pytest.raises(ValueError, match="physical plant has 6"):
        eh.simulate(eh.paper_placed_gains(), sc, dataclasses.replace(CLOSED, T=0.01))
    with pytest.raises(ValueError, match="plant must be one of"):
        eh.SimConfig(plant="real")
