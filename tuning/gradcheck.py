"""Autodiff against central finite differences of the tuning objective (``eha check-grad``).

The check runs in float64 on a short segment per axis of the smoothed loop (tanh law at the
row's φ, smooth friction, ±10 mA, the controller at ``control_rate``), in the log-space
parameters the tuner descends (:class:`tuning.space.Space` with log k4/φ), so it tests the
gradient the tuner uses, through the same loop.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

import ehajax as eh

from .objective import Objective, scenario_set
from .optimize import grad_fn
from .space import Space

__all__ = ["GradCheck", "gradient_check"]


@dataclasses.dataclass(frozen=True)
class GradCheck:
    """One gradient check: the objective, and per parameter its autodiff and central-difference
    derivatives and their relative difference |ad − fd| / max(|fd|, 1e-12)."""

    value: float
    theta: np.ndarray
    names: tuple
    autodiff: np.ndarray
    central: np.ndarray
    rel_error: np.ndarray
    space: Space

    @property
    def worst(self) -> float:
        return float(np.max(self.rel_error))


def gradient_check(gains: eh.Gains, space: str = "eigs", T: float = 0.05, control_rate: float = 1e4,
                   eps: float = 1e-6) -> GradCheck:
    """Compare the tuner's ``jacfwd`` gradient of the tuning objective (:func:`tuning.optimize.grad_fn`,
    the loop as the tuner runs it) with central differences of step ``eps`` in log-space at
    ``gains`` (their φ and branch), on the first training segment on each axis (x, y, z) at
    M = 300 N, ``T`` seconds at dt = 1e-5 s.

    Needs float64 (``jax_enable_x64``; a ``ValueError`` otherwise): in float32 the differences'
    rounding, not the derivative, would set the error.  The ZOH loop is rough at steps much
    larger than 1e-6, where the differences stop measuring the derivative.
    """
    if not jax.config.jax_enable_x64:
        raise ValueError("gradient_check needs float64: set jax.config.update('jax_enable_x64', True) first")
    if not (eps > 0 and T > 0 and control_rate > 0):
        raise ValueError(f"eps, T and control_rate must be > 0, got {eps}, {T}, {control_rate}")
    sp = Space(space, tune_phi=True)  # the smoothed law at the row's φ; log(k4/φ) is a parameter too
    sc, _ = scenario_set(1, 0, "train", [300.0], dtype=np.float64)
    cfg = eh.SimConfig(T=T, dt=1e-5, control_every=eh.SimConfig.control_every_for(control_rate, 1e-5),
                       friction="smooth", u_max=0.01, dtype="float64")
    obj = Objective(sp, sc, cfg, switch="tanh", branch=gains.branch)
    theta = np.asarray(sp.theta(gains), np.float64)
    f = jax.jit(lambda th: obj(th))
    value, ad = grad_fn(obj, "fwd")(theta)  # the tuner's own (value, jacfwd) call, one run for both
    ad = np.asarray(ad)
    fd = np.empty_like(ad)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = eps
        fd[i] = (float(f(theta + e)) - float(f(theta - e))) / (2 * eps)
    rel = np.abs(ad - fd) / np.maximum(np.abs(fd), 1e-12)
    return GradCheck(float(value), theta, tuple(sp.names), ad, fd, rel, sp)
