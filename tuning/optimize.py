"""Optimisers over θ: gradient descent with step acceptance (adam or L-BFGS, pathwise or
Gaussian-smoothing gradients) and the cross-entropy method.

Each takes an :class:`tuning.objective.Objective` (a pytree, passed to the jitted functions as an
argument, so one compiled program serves every row of a table) and a start θ0 and returns ``(θ, history)``;
``history`` is a list of per-iteration dicts, also written as JSON lines by ``log`` when given.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

import ehajax as eh

from .objective import evaluate

__all__ = ["descend", "cem", "grad_fn", "value_and_grad", "Smoothing", "GRAD_MODES", "ESTIMATORS", "DESCENT"]

GRAD_MODES = ("fwd", "rev")
ESTIMATORS = ("auto", "pathwise", "smoothing")
DESCENT = ("adam", "sgd", "lbfgs")


def _value_and_grad(f, mode: str):
    """(value, gradient) of ``f(θ, *args)`` w.r.t. θ, unjitted (:func:`grad_fn`)."""
    if mode == "fwd":
        def vg(theta, *args):
            jac, val = jax.jacfwd(lambda t: (f(t, *args),) * 2, has_aux=True)(theta)
            return val, jac
        return vg
    if mode == "rev":
        return jax.value_and_grad(f)
    raise ValueError(f"grad mode must be one of {GRAD_MODES}, got {mode!r}")


def grad_fn(objective, mode: str = "fwd"):
    """Jitted (value, gradient) of ``objective(θ, *args)`` w.r.t. θ.

    ``fwd``: ``jax.jacfwd`` (5 parameters → 5 tangents carried with the forward run, no stored
    trajectory); the value comes out of the same run as an auxiliary output, not a second
    forward pass.  ``rev``: ``jax.value_and_grad`` (use with ``SimConfig(checkpoint=True)``).
    """
    return jax.jit(_value_and_grad(objective, mode))


@functools.partial(jax.jit, static_argnames="mode")
def value_and_grad(objective, theta, phi, scenarios, mode: str = "fwd"):
    """:func:`grad_fn` of ``objective.of_scenarios(·, φ, scenarios)`` with the objective as an
    argument (a pytree, as in :func:`tuning.objective.evaluate`): compiled once per structure."""
    return _value_and_grad(lambda t: objective.of_scenarios(t, phi, scenarios), mode)(theta)


def _line_value(theta, *, objective, phi, scenarios):
    # the line search's value_fn: optax passes it the keyword arguments named in its signature
    return evaluate(objective, theta, phi, scenarios)


@functools.lru_cache(maxsize=None)
def _stepper(method: str, lr: float, clip: float, space):
    """The optimiser and its jitted step for one setting, shared by every descent with it (a
    new jit per call compiled the same step again for each row)."""
    if method == "lbfgs":
        opt = optax.lbfgs()
    else:
        base = optax.adam(lr) if method == "adam" else optax.sgd(lr)
        opt = optax.chain(optax.clip_by_global_norm(clip), base, _linesearch())

    @jax.jit
    def update(g, state, theta, v, objective, phi, scenarios):
        upd, state = opt.update(g, state, theta, value=v, grad=g, value_fn=_line_value, objective=objective,
                                phi=phi, scenarios=scenarios)
        # θ keeps its dtype (with x64 on, the float64 bounds of clip would promote it, and the next
        # step would compile again)
        step = optax.apply_updates(theta, upd).astype(theta.dtype)
        trial = space.clip(step).astype(theta.dtype)
        return trial, jnp.any(trial != step), state

    return opt, update


def _record(history, log, row):
    history.append(row)
    if log is not None:
        log(row)


@dataclasses.dataclass(frozen=True)
class Smoothing:
    """Gaussian-smoothing (randomized-smoothing) gradient estimate of f at θ:

        ĝ = 1/(2Nσ) · Σ_i [f(θ + σ ε_i) − f(θ − σ ε_i)] ε_i,   ε_i ~ N(0, I),

    the gradient of E f(θ + σε), which stays informative where the pathwise gradient of the
    sampled loop does not (relay limit cycles, the sign law; Suh et al. 2022).  The 2N + 1
    points run as one batched call; common random numbers: the same scenarios for all.
    Non-finite values (a diverged loop, θ over the chattering budget) count as the batch's
    worst finite value, so the estimate points away from them.
    """

    pairs: int = 16
    sigma: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if self.pairs < 1 or not self.sigma > 0:
            raise ValueError(f"smoothing needs pairs >= 1 and sigma > 0, got {self.pairs}, {self.sigma}")

    def estimate(self, f_pop, theta, rng):
        """(f(θ), ĝ) with ``f_pop`` mapping a population (P, n) to (P,) values."""
        theta = np.asarray(theta, np.float64)
        eps = rng.standard_normal((self.pairs, theta.size))
        pop = np.concatenate([theta[None], theta + self.sigma * eps, theta - self.sigma * eps])
        raw = np.asarray(f_pop(jnp.asarray(pop, jnp.float32)), np.float64)
        finite = np.isfinite(raw)
        if not finite[1:].any():
            return float(raw[0]), np.zeros_like(theta)
        v = np.where(finite, raw, raw[finite].max())
        plus, minus = v[1:self.pairs + 1], v[self.pairs + 1:]
        return float(raw[0]), ((plus - minus)[:, None] * eps).mean(0) / (2 * self.sigma)


def _linesearch():
    # Backtracking on the adam direction: the step is halved until the objective does not
    # increase, at most 8 times; every step starts from the full adam step (increase_factor
    # inf): carried over, the shortened length collapsed for good at the chattering budget's
    # boundary, where many trials fail in a row (measured: stuck from iteration 40).  No Armijo slope
    # term (slope_rtol = 0): the sampled loop's cost is rough at small scales (|Δu| kinks), so
    # a decrease predicted by the gradient is often not realised at short steps, and with the
    # default 1e-4 the step length collapsed to nothing within 10 iterations (measured).
    return optax.scale_by_backtracking_linesearch(max_backtracking_steps=8, slope_rtol=0.0, decrease_factor=0.5,
                                                  increase_factor=math.inf, max_learning_rate=1.0)


def descend(objective, theta0, iters: int, method: str = "adam", lr: float = 0.05, clip: float = 1.0,
            estimator: str = "auto", grad_mode: str = "fwd", smoothing: Smoothing = Smoothing(), phi=None,
            growth=None, validate=None, val_every: int = 10, patience: int = 3, max_rejections: int = 6,
            log=None, progress: bool = True, it0: int = 0, label: str | None = None, resample=None):
    """Gradient descent with step acceptance on θ: no accepted step makes the objective worse.

    ``method``: ``adam`` (optax adam + global-norm clipping, then a backtracking line search on
    that direction) or ``lbfgs`` (``optax.lbfgs`` with its zoom line search, pathwise gradients
    in reverse mode).  Either way the trial point is kept only if its objective is finite and
    not above the current one; otherwise θ stays and the next step is shorter.

    ``estimator`` (adam): ``pathwise`` (``grad_fn``), ``smoothing`` (:class:`Smoothing`) or
    ``auto``: pathwise where ``growth(θ)`` (the tangent-growth rate, 1/s) is below
    :data:`ehajax.SMOOTH_GROWTH`, the pathwise gradient is finite and the last step was not a
    rejected pathwise one, else smoothing (so while steps are rejected the two alternate).
    With pathwise gradients and ``growth`` given, a trial point whose growth rate is above
    :data:`ehajax.SMOOTH_GROWTH` is rejected too: the descent does not walk into the relay
    regime, where its next gradient would be noise.  Two cases always use smoothing
    under ``auto``: the sign law (``objective.switch == "sign"``: no useful pathwise gradient) and
    a finite chattering budget with the paper's hard ± branch (``objective.branch == 0``): that
    law is discontinuous where the spool crosses zero, which makes Σ|Δu| rough in θ; at a budgeted
    optimum the pathwise slope along −ĝ was −1.45 against central differences of −0.06..+0.04
    for steps 1e-3..3e-2, so adam's steps were rejected one after another.  With a blended
    branch (``ehajax.controller.b4_bar``) the law is continuous and pathwise gradients are used.

    ``validate(θ) -> float`` (optional) is checked every ``val_every`` iterations; the run stops
    after ``patience`` checks without improvement and the best validated θ is returned.  It also
    stops after ``max_rejections`` rejected steps in a row: θ is then at a point that no step the
    line search tries improves on.

    ``resample(k) -> Scenario`` (optional) gives step k its own batch (same shapes), in place of
    ``objective.scenarios``: the value and gradient at θ, the line search and the acceptance test
    of that step all run on it (common random numbers), so a step is accepted when it improves
    on the current θ over that step's draw.
    ``objective`` is passed to the jitted functions as an argument (:func:`tuning.objective.evaluate`):
    an :class:`~tuning.objective.Objective`, or another pytree with ``of_scenarios``, ``space``,
    ``scenarios``, ``switch``, ``budget``, ``n`` and ``config``.  Descents whose objectives share
    a structure (the rows of one ``eha tune``) share their compiled programs.
    Returns ``(θ, history)``.
    """
    if method not in DESCENT:
        raise ValueError(f"descent method must be one of {DESCENT}, got {method!r}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    space = objective.space
    sc = objective.scenarios
    value = lambda th, scenarios: evaluate(objective, th, phi, scenarios)  # noqa: E731
    f_pop = lambda pop: value(pop, sc)  # noqa: E731
    if method == "lbfgs":
        estimator, grad_mode = "pathwise", "rev"
    vg = lambda th, scenarios: value_and_grad(objective, th, phi, scenarios, grad_mode)  # noqa: E731
    opt, update = _stepper(method, float(lr), float(clip), space)
    if estimator == "auto" and (objective.switch == "sign" or (np.isfinite(objective.budget) and not objective.branch)):
        estimator = "smoothing"

    rng = np.random.default_rng(smoothing.seed)
    theta = jnp.asarray(theta0, jnp.float32)
    # strong types throughout: the line search's initial step count is a weak int, its updated one
    # is not, so the step compiled a second time on its second call (measured, 3.4 s a descent)
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.result_type(a)), opt.init(theta))
    theta, state = eh.replicated_like((theta, state), sc)  # placed as the step returns them
    history = []
    best_theta, best_val, bad = theta, np.inf, 0
    rejected_last, n_rejected = None, 0  # the estimator of the last step, if it was rejected
    rate = None  # tangent growth at θ, when known
    traj_s = 0.0  # primal trajectory-seconds simulated (a jacfwd pass counts once; its tangents cost more)
    batch_s = objective.n * objective.config.T
    name = label or method
    bar = tqdm(total=iters, desc=name, disable=not progress, leave=False)
    for k in range(iters):
        t0 = time.perf_counter()
        row = {"iter": it0 + k, "method": name}
        if resample is not None:
            sc = resample(it0 + k)
        use = estimator
        if estimator == "auto":
            if rate is None:  # else: the accepted trial's rate, measured last step
                rate = float(np.max(np.asarray(growth(theta)))) if growth is not None else -np.inf
            row["growth"] = rate
            # after a rejected pathwise step, a smoothed one; after a rejected smoothed step, the
            # pathwise one again (from the optimiser's updated state): at a kink of the sampled
            # loop's cost a run of smoothed steps was rejected until the descent stopped
            use = "smoothing" if rate > eh.SMOOTH_GROWTH or rejected_last == "pathwise" else "pathwise"
        if use == "pathwise":
            traj_s += batch_s
            val, g = vg(theta, sc)
            val, g = float(val), np.asarray(g, np.float64)
            if estimator == "auto" and not np.all(np.isfinite(g)):
                use = "smoothing"
        if use == "smoothing":
            traj_s += (2 * smoothing.pairs + 1) * batch_s
            val, g = smoothing.estimate(f_pop, np.asarray(theta), rng)
        row.update(estimator=use, objective=val, grad_norm=float(np.linalg.norm(g)),
                   theta=np.asarray(theta).tolist(), params=space.describe(theta))
        if not np.isfinite(val) or not np.all(np.isfinite(g)):
            if resample is not None and n_rejected + 1 < max_rejections:
                # this draw puts the current θ over the budget (or out of reach): skip to the next draw
                n_rejected += 1
                row.update(accepted=False, skipped="non-finite objective or gradient on this draw",
                           s=time.perf_counter() - t0, traj_s=traj_s)
                _record(history, log, row)
                bar.update(1)
                continue
            row["stopped"] = "non-finite objective or gradient at the current θ"
            _record(history, log, row)
            break
        if validate is not None and (k % val_every == 0 or k == iters - 1):
            v = float(validate(theta))
            row["validation"] = v
            # (the first finite check always improves on inf: inf − 1e-9·inf would be NaN)
            if v < best_val and (not np.isfinite(best_val) or v < best_val - 1e-9 * abs(best_val)):
                best_theta, best_val, bad = theta, v, 0
            else:
                bad += 1
        trial, clipped, state = update(jnp.asarray(g, jnp.float32), state, theta, jnp.float32(val), objective, phi, sc)
        # the line search's own value at its point, unless space.clip moved it (one forward run saved)
        ls_value = getattr(state[-1], "value", None)
        v_trial = float(value(trial, sc) if bool(clipped) or ls_value is None else ls_value)
        info = getattr(state[-1], "info", None)  # the line search's own evaluations (adam, sgd)
        traj_s += batch_s * (1 + (int(info.num_linesearch_steps) if info is not None else 0))
        accepted = bool(np.isfinite(v_trial) and v_trial <= val)
        if accepted and use == "pathwise" and growth is not None:
            row["trial_growth"] = float(np.max(np.asarray(growth(trial))))
            accepted = row["trial_growth"] <= eh.SMOOTH_GROWTH
        rejected_last = None if accepted else use
        row.update(accepted=accepted, trial_objective=v_trial, s=time.perf_counter() - t0, traj_s=traj_s)
        _record(history, log, row)
        bar.update(1)
        bar.set_postfix(J=f"{val:.4g}", est=use[0])
        n_rejected = 0 if accepted else n_rejected + 1
        if accepted:
            theta, rate = trial, row.get("trial_growth")
        if n_rejected >= max_rejections:
            _record(history, log, {"iter": it0 + k + 1, "method": name,
                                   "stopped": f"{max_rejections} steps in a row rejected"})
            break
        if validate is not None and bad >= patience:
            _record(history, log, {"iter": it0 + k + 1, "method": name,
                                   "stopped": f"early stop: validation did not improve in {patience} checks"})
            break
    bar.close()
    if validate is not None:
        start_val = next((h["validation"] for h in history if "validation" in h), None)
        v_end = float(validate(theta))
        if np.isfinite(best_val) and not v_end <= best_val:  # keep the best validated θ
            theta, v_end = best_theta, best_val
        _record(history, log, {"iter": it0 + len([h for h in history if "accepted" in h]), "method": name,
                               "final": True, "validation_start": start_val, "validation_end": v_end,
                               "accepted_steps": sum(bool(h.get("accepted")) for h in history)})
    return np.asarray(theta), history


def cem(objective, theta0, phi: float, generations: int, population: int = 32, elite: float = 0.25,
        sigma0: float = 1.0, seed: int = 0, log=None, progress: bool = True, it0: int = 0, resample=None):
    """Cross-entropy method: diagonal Gaussian in θ, refit to the elite fraction each generation.

    Every generation is one call of the jitted objective on the whole population (P·B
    scenarios in one batch, sharded like ``objective.scenarios``).  Deterministic for a fixed seed (NumPy generator).  Diverged
    candidates count with infinite cost.  ``resample(g) -> Scenario`` (optional) gives
    generation g its own batch, common to the whole population; the best θ is then the best of
    its own generation's draw, so ``objective`` values of different generations are not compared.
    """
    space = objective.space
    rng = np.random.default_rng(seed)
    f = lambda th, sc: evaluate(objective, th, phi, sc)  # noqa: E731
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
        sc = objective.scenarios if resample is None else resample(it0 + gen)
        if resample is not None:
            best_val = np.inf  # another draw: the incumbent is the current mean (pop[0]), re-evaluated
        vals = np.asarray(f(jnp.asarray(pop, jnp.float32), sc), np.float64)
        vals = np.where(np.isfinite(vals), vals, np.inf)
        order = np.argsort(vals, kind="stable")
        el = pop[order[:n_elite]]
        mean, std = el.mean(0), np.maximum(el.std(0), 0.02)
        if vals[order[0]] < best_val:
            best_val, best_theta = float(vals[order[0]]), pop[order[0]].copy()
        _record(history, log, {"iter": it0 + gen, "method": "cem",
                               "traj_s": (gen + 1) * population * objective.n * objective.config.T,
                               "phi": None if phi is None else float(phi), "objective": best_val,
                               "generation_best": float(vals[order[0]]), "generation_median": float(np.median(vals)),
                               "theta": best_theta.tolist(), "params": space.describe(best_theta),
                               "std": std.tolist(), "s": time.perf_counter() - t0})
    if resample is not None:  # each generation's best won on its own draw: the distribution's mean is the estimate
        best_theta = np.clip(mean, lo, hi)
    return best_theta, history
