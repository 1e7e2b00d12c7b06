"""Optimisers over θ: optax adam with φ continuation, the cross-entropy method, and hybrid.

Each takes an :class:`tuning.objective.Objective` and a start θ0 and returns ``(θ, history)``;
``history`` is a list of per-iteration dicts, also written as JSON lines by ``log`` when given.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

__all__ = ["adam", "cem", "grad_fn", "GRAD_MODES"]

GRAD_MODES = ("fwd", "rev")


def grad_fn(objective, mode: str = "fwd"):
    """Jitted (value, gradient) of ``objective(θ, *args)`` w.r.t. θ.

    ``fwd``: ``jax.jacfwd`` (5 parameters → 5 tangents carried with the forward run, no stored
    trajectory); the value comes out of the same run as an auxiliary output, not a second
    forward pass.  ``rev``: ``jax.value_and_grad`` (use with ``SimConfig(checkpoint=True)``).
    """
    if mode == "fwd":
        def vg(theta, *args):
            jac, val = jax.jacfwd(lambda t: (objective(t, *args),) * 2, has_aux=True)(theta)
            return val, jac
    elif mode == "rev":
        vg = jax.value_and_grad(objective)
    else:
        raise ValueError(f"grad mode must be one of {GRAD_MODES}, got {mode!r}")
    return jax.jit(vg)


def _record(history, log, row):
    history.append(row)
    if log is not None:
        log(row)


def adam(objective, theta0, phi_stages, iters: int, lr: float = 0.05, clip: float = 1.0, grad_mode: str = "fwd",
         validate=None, val_every: int = 10, patience: int = 3, log=None, progress: bool = True,
         it0: int = 0):
    """Adam + global-norm clipping on θ, with φ shrunk by stages (``iters`` split over them).

    ``validate(θ, φ) -> float`` (optional) is checked every ``val_every`` iterations; a stage
    stops early after ``patience`` checks without improvement and the best validated θ is kept.
    """
    vg = grad_fn(objective.of_scenarios, grad_mode)
    space = objective.space
    theta = jnp.asarray(theta0, jnp.float32)
    history = []
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))
    per_stage = max(1, iters // len(phi_stages))
    it = it0
    bar = tqdm(total=per_stage * len(phi_stages), desc="adam", disable=not progress, leave=False)
    for stage, phi in enumerate(phi_stages):
        state = opt.init(theta)
        best_theta, best_val, bad = theta, np.inf, 0  # best is re-judged at each φ
        for k in range(per_stage):
            t0 = time.perf_counter()
            val, g = vg(theta, phi, objective.scenarios)
            if not np.isfinite(float(val)) or not np.all(np.isfinite(np.asarray(g))):
                _record(history, log, {"iter": it, "method": "adam", "stage": stage, "phi": float(phi),
                                       "objective": float(val), "stopped": "non-finite objective or gradient"})
                break
            upd, state = opt.update(g, state, theta)
            theta_new = space.clip(optax.apply_updates(theta, upd))
            row = {"iter": it, "method": "adam", "stage": stage, "phi": float(phi), "objective": float(val),
                   "grad_norm": float(jnp.linalg.norm(g)), "theta": np.asarray(theta).tolist(),
                   "params": space.describe(theta), "s": time.perf_counter() - t0}
            if validate is not None and (k % val_every == 0 or k == per_stage - 1):
                v = float(validate(theta, phi))
                row["validation"] = v
                # (the first finite check always improves on inf: inf − 1e-9·inf would be NaN)
                if v < best_val and (not np.isfinite(best_val) or v < best_val - 1e-9 * abs(best_val)):
                    best_theta, best_val, bad = theta, v, 0
                else:
                    bad += 1
            _record(history, log, row)
            bar.update(1)
            bar.set_postfix(J=f"{float(val):.4g}", phi=f"{phi:g}")
            it += 1
            theta = theta_new
            if validate is not None and bad >= patience:
                _record(history, log, {"iter": it, "method": "adam", "stage": stage, "phi": float(phi),
                                       "stopped": f"early stop: validation did not improve in {patience} checks"})
                break
        if validate is not None and np.isfinite(best_val):
            theta = best_theta
    bar.close()
    return np.asarray(theta), history


def cem(objective, theta0, phi: float, generations: int, population: int = 32, elite: float = 0.25,
        sigma0: float = 1.0, seed: int = 0, log=None, progress: bool = True, it0: int = 0):
    """Cross-entropy method: diagonal Gaussian in θ, refit to the elite fraction each generation.

    Every generation is one call of the jitted objective on the whole population (P·B
    scenarios in one batch, sharded like ``objective.scenarios``).  Deterministic for a fixed seed (NumPy generator).  Diverged
    candidates count with infinite cost.
    """
    space = objective.space
    rng = np.random.default_rng(seed)
    f = jax.jit(lambda th, sc: objective.of_scenarios(th, phi, sc))
    mean = np.asarray(theta0, np.float64)
    std = np.full_like(mean, sigma0)
    lo, hi = space.lower, space.upper
    n_elite = max(2, int(round(elite * population)))
    best_theta, best_val = mean.copy(), np.inf
    history = []
    for gen in tqdm(range(generations), desc="cem", disable=not progress, leave=False):
        t0 = time.perf_counter()
        pop = np.clip(mean + std * rng.standard_normal((population, mean.size)), lo, hi)
        pop[0] = np.clip(mean, lo, hi)  # keep the current mean in the race
        vals = np.asarray(f(jnp.asarray(pop, jnp.float32), objective.scenarios), np.float64)
        vals = np.where(np.isfinite(vals), vals, np.inf)
        order = np.argsort(vals, kind="stable")
        el = pop[order[:n_elite]]
        mean, std = el.mean(0), np.maximum(el.std(0), 0.02)
        if vals[order[0]] < best_val:
            best_val, best_theta = float(vals[order[0]]), pop[order[0]].copy()
        _record(history, log, {"iter": it0 + gen, "method": "cem", "phi": float(phi), "objective": best_val,
                               "generation_best": float(vals[order[0]]), "generation_median": float(np.median(vals)),
                               "theta": best_theta.tolist(), "params": space.describe(best_theta),
                               "std": std.tolist(), "s": time.perf_counter() - t0})
    return best_theta, history
