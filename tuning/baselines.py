"""The same closed loop written twice outside JAX: plain NumPy (fixed-step RK4) and SciPy RK45.

``eha bench`` times them beside ``ehajax`` and the tests use them as outside references. They
are written from the equations, not from ``ehajax``'s functions: the Chen derivatives are
analytic (Jacobian products) rather than nested ``jvp``, and the control law is spelled out.
Setting: tanh switching, smooth or no friction, current limit, no disturbance dynamics beyond
the constant M.  Only parameter *values* come from ``ehajax``'s dataclasses.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ehajax import ChenParams, FrictionParams, Gains, PlantParams

__all__ = ["numpy_rk4", "scipy_rk45"]


def _chen(X, c: ChenParams):
    x, y, z = X
    return np.array([c.a * (y - x), (c.c - c.a) * x - x * z + c.c * y, x * y - c.b * z])


def _reference(X, axis, c: ChenParams):
    """(r, ṙ, r̈, r⃛) from the Chen state: Ẋ = F, Ẍ = J·F, X⃛ = J·Ẍ + J̇·F (J̇ linear in F)."""
    x, y, z = X
    F = _chen(X, c)
    zeros = np.zeros_like(x)
    J = np.array([[-c.a + zeros, c.a + zeros, zeros], [c.c - c.a - z, c.c + zeros, -x], [y, x, -c.b + zeros]])
    d2 = np.einsum("ij...,j...->i...", J, F)
    Jdot = np.array([[zeros, zeros, zeros], [-F[2], zeros, -F[0]], [F[1], F[0], zeros]])
    d3 = np.einsum("ij...,j...->i...", J, d2) + np.einsum("ij...,j...->i...", Jdot, F)
    pick = lambda v: np.choose(axis, v)  # noqa: E731
    return c.scale * np.array([pick(X), pick(F), pick(d2), pick(d3)])


def _root(x3, x4, p: PlantParams):
    return np.sqrt(np.maximum(p.Ps - np.sign(x4) * x3, 1e-6 * p.Ps))


def _control(x, z0, ref, p: PlantParams, g: Gains, u_max):
    """u of (24) with tanh(s/φ); the block states of (13)–(21) written out."""
    x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
    a21, a22, b2 = p.ks / p.m, p.bd / p.m, p.area / p.m
    r, r1, r2, r3 = ref
    z1, z2 = x1 - r, x2 - r1
    z3 = b2 * x3 + g.k0 * z0 + g.k1 * z1 + g.k2 * z2 - a21 * r - a22 * r1 - r2
    # ż3 along the design model, with x3 eliminated through z3 (derivation in ehajax.controller)
    f3 = (
        (p.beta - g.k2) * g.k0 * z0
        + (g.k0 + p.beta * g.k1 - g.k2 * (a21 + g.k1)) * z1
        + (g.k1 + p.beta * g.k2 - b2 * p.alpha - g.k2 * (a22 + g.k2)) * z2
        + (g.k2 - p.beta) * z3
    )
    d3 = -a21 * p.beta * r - (b2 * p.alpha + a22 * p.beta + a21) * r1 - (p.beta + a22) * r2 - r3
    root = _root(x3, x4, p)
    s = f3 + g.k3 * z3 + d3 + b2 * p.gamma * root * x4
    b4 = p.gamma * b2 * (p.Ka / p.tau) * root
    u = -g.k4 / b4 * np.tanh(s / g.phi)
    return u if u_max is None else np.clip(u, -u_max, u_max)


def _field(y, u, axis, p: PlantParams, fr: FrictionParams, c: ChenParams, friction: str):
    """ẏ for y = (x1..x5, z0, X1..X3) on the first axis: plant (27), z0' = e, Chen (28)."""
    x1, x2, x3, x4, x5 = y[:5]
    X = y[6:9]
    f_app = -p.ks * x1 - p.bd * x2 + p.area * x3 - p.M
    if friction == "smooth":
        f_app = f_app - np.tanh(x2 / fr.v_smooth) * (fr.Fc + (fr.Fs - fr.Fc) * np.exp(-((x2 / fr.vs) ** 2)))
    elif friction != "off":
        raise ValueError("the baselines model friction 'off' or 'smooth' only")
    dx3 = -p.alpha * x2 - p.beta * x3 + p.gamma * _root(x3, x4, p) * x4
    dx5 = -p.cn * x4 - p.bn * x5 + p.an * u
    r = c.scale * np.choose(axis, X)
    return np.concatenate([np.array([x2, f_app / p.m, dx3, x5, dx5, x1 - r]), _chen(X, c)])


def _y0(chen0, axis, c):
    X = np.asarray(chen0, np.float64).T  # (3, B)
    ref = _reference(X, axis, c)
    zeros = np.zeros_like(ref[0])
    return np.concatenate([np.array([ref[0], ref[1], zeros, zeros, zeros, zeros]), X])


def numpy_rk4(gains: Gains, chen0, axis, T: float, dt: float, plant=PlantParams(), friction_params=FrictionParams(),
              chen=ChenParams(), friction: str = "smooth", u_max: float | None = 0.01) -> np.ndarray:
    """RMS tracking error [m] per scenario, shape (B,): control each step, held over the RK4 step.

    ``chen0`` (B, 3) and ``axis`` (B,) as for :class:`ehajax.Scenario`.  Vectorised over B, one
    Python-level RK4 step at a time (the fair way to write it in NumPy).
    """
    axis = np.asarray(axis)
    y = _y0(chen0, axis, chen)
    n = int(round(T / dt))
    sum_e2 = np.zeros(y.shape[1])
    f = lambda y, u: _field(y, u, axis, plant, friction_params, chen, friction)  # noqa: E731
    for _ in range(n):
        u = _control(y[:5], y[5], _reference(y[6:9], axis, chen), plant, gains, u_max)
        k1 = f(y, u)
        k2 = f(y + 0.5 * dt * k1, u)
        k3 = f(y + 0.5 * dt * k2, u)
        k4 = f(y + dt * k3, u)
        y = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        sum_e2 += (y[0] - chen.scale * np.choose(axis, y[6:9])) ** 2
    return np.sqrt(sum_e2 / n)


def scipy_rk45(gains: Gains, chen0, axis: int, T: float, plant=PlantParams(), friction_params=FrictionParams(),
               chen=ChenParams(), friction: str = "smooth", u_max: float | None = 0.01, rtol: float = 1e-6,
               atol: float = 1e-9, n_eval: int = 2001) -> tuple[float, int]:
    """One scenario with ``solve_ivp`` (RK45, continuous-time tanh law inside the right-hand side).

    Returns ``(rms_error [m] over n_eval evenly spaced samples, number of RHS evaluations)``.
    """
    axis = np.asarray(axis)

    def rhs(_t, y):
        yc = y[:, None]
        u = _control(yc[:5], yc[5], _reference(yc[6:9], axis[None], chen), plant, gains, u_max)
        return _field(yc, u, axis[None], plant, friction_params, chen, friction)[:, 0]

    y0 = _y0(np.asarray(chen0)[None], axis[None], chen)[:, 0]
    # atol is per state: the states span 1e-5 m (spool) to 1e7 Pa (pressure)
    scale = np.array([1e-2, 1e-1, 1e6, 1e-5, 1e-2, 1e-3, 10.0, 10.0, 10.0])
    t_eval = np.linspace(0.0, T, n_eval)
    sol = solve_ivp(rhs, (0.0, T), y0, method="RK45", rtol=rtol, atol=atol * scale / 1e-3, t_eval=t_eval)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    e = sol.y[0] - chen.scale * sol.y[6 + int(axis)]
    return float(np.sqrt(np.mean(e[1:] ** 2))), int(sol.nfev)
