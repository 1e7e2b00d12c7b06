"""The derivation of f̄3, d̄3 and z4 (eqs 13–24) checked on the design model (9)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehajax import (
    FrictionParams,
    Gains,
    PlantParams,
    b4_bar,
    block_states,
    chen_field,
    control,
    d3_bar,
    design_field,
    reference_derivatives,
    sample_segments,
)

P0 = PlantParams(M=0.0)  # the identity holds with the unknown disturbance absent (Remark 1)
G = Gains(k0=837.0, k1=827.9, k2=46.1, k3=100.0, k4=9.6e7)


def _augmented(w, u, p, axis):
    """w = (x1..x4, z0, X1..X3) under the design model, integral block and Chen flow."""
    x, X = w[:4], w[5:]  # w[4] = z0 does not enter its own rate
    r = reference_derivatives(X, axis)[0]
    return jnp.concatenate([design_field(x, u, p, FrictionParams(), "off"), (x[0] - r)[None], chen_field(X)])


def _z(w, p, g, axis):
    return block_states(w[:4], w[4], reference_derivatives(w[5:], axis), p, g)


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    X = sample_segments(n, seed=seed)
    out = []
    for i in range(n):
        axis = i % 3
        ref = np.asarray(reference_derivatives(jnp.array(X[i]), axis))
        x = [ref[0] + rng.normal(0, 0.01), ref[1] + rng.normal(0, 0.2), rng.uniform(-0.8, 0.8) * P0.Ps,
             rng.choice([-1, 1]) * rng.uniform(1e-4, 1e-2)]
        out.append((np.r_[x, rng.normal(0, 1e-3), X[i]], rng.normal(0, 0.01), axis))
    return out


@jax.jit
def _zdot_jit(w, u, p, g, axis):
    return jax.jvp(lambda v: _z(v, p, g, axis), (w,), (_augmented(w, u, p, axis),))


def _zdot(w, u, p, g, axis):
    z, zd = _zdot_jit(jnp.asarray(w), u, p, g, axis)
    return np.asarray(z), np.asarray(zd)


@pytest.mark.parametrize("seed", [0, 1])
def test_transformed_dynamics_are_the_linear_system(seed):
    """On the design model without friction: (15)–(17), (19)–(21) hold at 100 random states."""
    a21, a22 = P0.ks / P0.m, P0.bd / P0.m
    for w, u, axis in _random_states(60, seed):
        z, zd = _zdot(w, u, P0, G, axis)
        z0, z1, z2, z3, z4 = z
        scale = np.max(np.abs(zd[:4])) + np.max(np.abs(z))
        expect = [
            z1,  # (17)
            z2,  # (15)
            -G.k0 * z0 - (a21 + G.k1) * z1 - (a22 + G.k2) * z2 + z3,  # (16) with (18)
            -G.k3 * z3 + z4,  # (19) with (20)/(21)
        ]
        np.testing.assert_allclose(zd[:4], expect, rtol=1e-10, atol=1e-11 * scale)


def test_papers_printed_f3_is_wrong_by_k2_k0_z0():
    """The printed f̄3 has only β·k0·z0; the identity needs (β − k2)·k0·z0."""
    w, u, axis = _random_states(1, 5)[0]
    z, zd = _zdot(w, u, P0, G, axis)
    miss = zd[3] - (-G.k3 * z[3] + z[4])
    assert abs(miss) < 1e-8 * abs(G.k2 * G.k0 * z[0])
    # Using the printed coefficient would leave a residual of exactly −k2·k0·z0.
    printed_z4 = z[4] + G.k2 * G.k0 * z[0]
    assert abs(zd[3] - (-G.k3 * z[3] + printed_z4) + G.k2 * G.k0 * z[0]) < 1e-8 * abs(G.k2 * G.k0 * z[0])


def test_d3_last_term_is_the_third_derivative():
    ref = jnp.array([0.0, 0.0, 0.0, 1.0])
    assert d3_bar(ref, P0) == pytest.approx(-1.0)
    ref = jnp.array([0.0, 0.0, 1.0, 0.0])
    assert d3_bar(ref, P0) == pytest.approx(-(P0.beta + P0.bd / P0.m))


def test_disturbance_enters_as_minus_M_over_m():
    """ż2 picks up −M/m (eq 3 subtracts M; the paper's (16) prints +w)."""
    p = PlantParams(M=300.0)
    w, u, axis = _random_states(1, 7)[0]
    _, zd = _zdot(w, u, p, G, axis)
    _, zd0 = _zdot(w, u, P0, G, axis)
    assert zd[2] - zd0[2] == pytest.approx(-300.0 / 24.0, rel=1e-9)


def test_sliding_variable_input_gain_is_b4_bar():
    """ṡ = f̄4 + b̄4·u + d̄4 (23): ∂ṡ/∂u = γ b̄2 (Ka/τ) √(Ps ∓ x3)."""
    for w, _, axis in _random_states(10, 3):
        sd = lambda u: _zdot(w, u, P0, G, axis)[1][4]  # noqa: E731
        slope = (sd(0.01) - sd(-0.01)) / 0.02
        np.testing.assert_allclose(slope, b4_bar(jnp.asarray(w), P0), rtol=1e-7)
        sign = np.sign(w[3])
        np.testing.assert_allclose(
            b4_bar(jnp.asarray(w), P0), P0.gamma * P0.area / P0.m * P0.Ka / P0.tau * np.sqrt(P0.Ps - sign * w[2]), rtol=1e-12
        )


@pytest.mark.parametrize("switch", ["sign", "tanh", "sat"])
def test_control_law_eq24(switch):
    g = G.replace(switch=switch, phi=1e4)
    w, _, axis = _random_states(1, 11)[0]
    ref = reference_derivatives(jnp.asarray(w[5:]), axis)
    u, s = control(jnp.asarray(w[:4]), w[4], ref, P0, g)
    sw = {"sign": np.sign(s), "tanh": np.tanh(s / 1e4), "sat": np.clip(s / 1e4, -1, 1)}[switch]
    assert u == pytest.approx(-g.k4 / b4_bar(jnp.asarray(w), P0) * sw)
    assert s == pytest.approx(block_states(jnp.asarray(w[:4]), w[4], ref, P0, g)[4])


def test_blended_branch_makes_the_law_continuous_at_zero_spool():
    """With the paper's ± branch, u jumps where x4 crosses 0 (b̄4 changes branch); blended over a
    spool width, b̄4 stays between the two branch values and u is continuous."""
    w, _, axis = _random_states(1, 5)[0]
    w = np.array(w)
    w[2] = 0.5 * P0.Ps  # a loaded cylinder: the branches differ by √3
    ref = reference_derivatives(jnp.asarray(w[5:]), axis)
    x = lambda x4: jnp.asarray(np.r_[w[:3], x4])  # noqa: E731
    for branch, continuous in ((0.0, False), (3e-3, True)):
        g = G.replace(switch="tanh", phi=1e9, branch=branch)  # s/φ tiny: u linear in s, no saturation
        u_plus, s_plus = control(x(1e-12), w[4], ref, P0, g)
        u_minus, s_minus = control(x(-1e-12), w[4], ref, P0, g)
        assert float(s_plus) == pytest.approx(float(s_minus), rel=1e-8)  # z4 is continuous either way
        ratio = float(u_plus / u_minus)
        assert ratio == pytest.approx(1.0 if continuous else np.sqrt((P0.Ps + w[2]) / (P0.Ps - w[2])), rel=1e-6)
    lo, hi = (float(b4_bar(x(v), P0)) for v in (1.0, -1.0))  # the two branch values
    for v in np.linspace(-0.01, 0.01, 21):
        assert lo * (1 - 1e-12) <= float(b4_bar(x(v), P0, 3e-3)) <= hi * (1 + 1e-12)
