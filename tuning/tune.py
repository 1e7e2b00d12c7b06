"""``eha tune``: a Pareto table of gains, one row per chattering budget and M condition.

Per condition (one M range, or one bucket of ``--schedule``) and chattering budget b [A/s]:

1. training set: ``segments`` Chen starts (split ``train``) × axes x, y, z × ``n_M`` M values
   spread over the range; smooth friction, 10 kHz ZOH, ±10 mA, plant step ``dt`` (5e-5 s by
   default: ``eha bench`` found the smoothed loop within 1 % up to 1e-4 s);
2. the law: b finite → tanh(s/φ) with log(k4/φ) searched with the gains, the ± branch of b̄4
   blended over ``branch`` [m] of spool travel (a continuous law: ``ehajax.controller.b4_bar``)
   and the budget on the mean Σ|Δu|/s as a log barrier (``tuning.objective``); b = inf → the
   paper's sign law itself (hard branch);
3. search: ``auto`` (the default: ``hybrid`` for the sign row, ``adam`` for the tanh rows), ``adam``
   (gradient descent with step acceptance, ``tuning.optimize.descend``), ``sgd``, ``lbfgs``, ``cem``
   (population) or ``hybrid`` (half CEM, then adam).  Every row starts at
   the paper's placed design with ``iters`` iterations; with ``continuation`` the rows run from the
   loosest budget to the tightest, each later one starting at the row before it with ``warm_iters``
   (its layer widened until the start meets the budget).  The gradient methods tune the sign row
   on a smooth surrogate (``surrogate``): the tanh law with its layer tuned and the blended branch,
   whose pathwise gradient is informative where the sign law's is not; the step acceptance runs on
   the surrogate and the validation that picks the returned θ runs on the sign law itself.  The
   descent stops early on a separate validation split (``val``);
4. held-out validation — the number that matters: ``heldout`` starts × 3 axes × M values
   drawn at random in the range (never a training value), with the row's own law, hard
   friction, 10 kHz ZOH over 1e-5 s plant steps, ±10 mA, 1 s; the same for the paper's placed
   design and the table's raw gains.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ehajax as eh

from .host import describe
from .io import atomic_write_json, atomic_write_text
from .objective import Objective, Weights, evaluate, scenario_set, spread
from .robust import failure_summary, plant_batch, with_budget_batch
from .optimize import ESTIMATORS, Smoothing, cem, descend
from .space import Space
from .table import dumps_json, row_from_gains, to_csv
from .uncertainty import load_spec

__all__ = ["TuneSettings", "tune", "conditions", "training_config", "validation_config", "heldout_M", "METHODS"]

METHODS = ("auto", "adam", "sgd", "lbfgs", "cem", "cma", "hybrid")
#: Default chattering budgets [A/s]; inf is the sign-law row.
BUDGETS = (0.1, 0.5, 2.0, float("inf"))


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    method: str = "auto"
    iters: int = 80
    segments: int = 8
    segment_length: float = 0.5
    M_range: tuple = (0.0, 600.0)
    n_M: int = 3
    schedule: tuple | None = None
    objective: str = "mean"
    seed: int = 0
    space: str = "eigs"
    complex_pair: bool = False
    budgets: tuple = BUDGETS
    warm_iters: int = 40
    phi0: float = 1e5
    branch: float = 3e-3
    train_friction: str = "smooth"
    estimator: str = "auto"
    surrogate: bool = True
    continuation: bool = False
    lr: float = 0.2
    population: int = 64
    grad_mode: str = "fwd"
    dt: float = 5e-5
    control_rate: float = 1e4
    u_max: float = 0.01
    heldout_segments: int = 10
    heldout_n_M: int = 4
    heldout_T: float = 1.0
    val_segments: int = 2
    delay: int = 0
    plant: str = "paper"
    uncertainty: str | None = None
    plants: int = 64
    val_plants: int = 128
    heldout_plants: int = 1000
    cvar_alpha: float = 0.1
    budget_segments: int = 2
    init: str | None = None
    weights: Weights = Weights()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {METHODS}, got {self.method!r}")
        if self.method == "cma":
            raise ValueError("--method cma is not implemented; use cem (the population method) or hybrid")
        for k in ("iters", "warm_iters", "segments", "n_M", "population", "heldout_segments", "heldout_n_M", "val_segments",
                  "plants", "val_plants", "heldout_plants", "budget_segments"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)!r}")
        lo, hi = self.M_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"--M-range must be LO,HI with LO < HI, got {self.M_range!r}")
        if self.schedule is not None and len(self.schedule) < 1:
            raise ValueError("--schedule needs at least one M value")
        if not self.budgets or not all(b > 0 for b in self.budgets):
            raise ValueError(f"chattering budgets must be > 0 A/s (inf for the sign law), got {self.budgets!r}")
        if not self.phi0 > 0:
            raise ValueError(f"--phi0 must be > 0, got {self.phi0!r}")
        if self.train_friction not in ("smooth", "hard"):
            raise ValueError(f"--train-friction must be smooth or hard, got {self.train_friction!r}")
        if not (np.isfinite(self.branch) and self.branch >= 0):
            raise ValueError(f"--branch must be >= 0 [m], got {self.branch!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"--estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.segment_length <= 0 or self.heldout_T <= 0:
            raise ValueError("segment lengths must be > 0")
        if self.plant not in eh.PLANTS:
            raise ValueError(f"--plant must be one of {tuple(eh.PLANTS)}, got {self.plant!r}")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"--delay must be an integer >= 0 (controller samples), got {self.delay!r}")
        if not 0 < self.cvar_alpha <= 1:
            raise ValueError(f"--cvar-alpha must be in (0, 1], got {self.cvar_alpha!r}")
        if self.uncertainty is not None and self.schedule is not None:
            raise ValueError("--uncertainty draws M from the spec: it does not combine with --schedule")


def validation_config(T: float = 1.0, delay: int = 0, plant: str = "paper") -> eh.SimConfig:
    """The held-out setting: 10 kHz ZOH over 1e-5 s RK4 steps, hard friction, ±10 mA, a
    computation delay of ``delay`` controller samples, on the ``plant`` model."""
    return eh.SimConfig(T=T, dt=1e-5, control_every=10, friction="hard", u_max=0.01, delay=delay, plant=plant)


def heldout_M(lo: float, hi: float, n: int, seed: int, avoid) -> np.ndarray:
    """n disturbance values drawn uniformly in [lo, hi], none equal to a training value."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    out = []
    avoid = np.asarray(avoid, np.float64)
    while len(out) < n:
        v = float(rng.uniform(lo, hi))
        if np.all(np.abs(v - avoid) > 1e-6 * max(1.0, abs(hi))):
            out.append(v)
    return np.sort(np.array(out))


def _summary(m, T: float) -> dict:
    """The row/validation summary, from :func:`ehajax.aggregate` (diverged scenarios excluded)."""
    a = eh.aggregate(m)

    def stat(k, s, scale=1.0):
        return None if a[k] is None else a[k][s] / scale

    return {
        "n": a["n"], "n_diverged": a["n_diverged"],
        "rms_mean": stat("rms_error", "mean"), "rms_p95": stat("rms_error", "p95"), "rms_max": stat("rms_error", "max"),
        "u_tv_per_s_mean": stat("u_tv", "mean", T), "frac_u_limit_mean": stat("frac_u_limit", "mean"),
        "max_x3_over_Ps": stat("max_x3_over_Ps", "max"),
    }


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def conditions(s: TuneSettings) -> list[dict]:
    """One condition per M bucket: the range it covers and its training M values."""
    if s.schedule is None:
        lo, hi = s.M_range
        return [{"M": [float(lo), float(hi)], "train_M": np.linspace(lo, hi, s.n_M).tolist()}]
    pts = sorted(float(v) for v in s.schedule)
    edges = [pts[0]] + [0.5 * (a + b) for a, b in zip(pts, pts[1:])] + [pts[-1]]
    out = []
    for i, p in enumerate(pts):
        lo, hi = edges[i], edges[i + 1]
        if hi <= lo:  # a single-point schedule: a small band around it
            lo, hi = p - 1.0, p + 1.0
        train = np.linspace(lo, hi, s.n_M).tolist() if s.n_M > 1 else [p]
        out.append({"M": [lo, hi], "M_nominal": p, "train_M": train})
    return out


def _row_method(method: str, law: str) -> str:
    """The search of one row: ``auto`` is the hybrid for the sign law and adam for a tanh row."""
    return ("hybrid" if law == "sign" else "adam") if method == "auto" else method


def _law(budget: float) -> str:
    return "sign" if not np.isfinite(budget) else "tanh"


def _budget_label(budget: float) -> str:
    return "inf" if not np.isfinite(budget) else f"{budget:g}"


def _feasible_start(obj: Objective, theta: np.ndarray, say) -> np.ndarray:
    """θ with the layer widened (k4/φ divided by 3 at a time) until it meets the budget."""
    if not obj.space.tune_phi:
        return theta
    th = np.array(theta, np.float64)
    for _ in range(12):
        # placed as the descent's θ, so the descent reuses this program
        if np.isfinite(float(evaluate(obj, eh.replicated_like(jnp.asarray(th, jnp.float32), obj.scenarios), None,
                                      obj.scenarios))):
            return th
        th[-1] -= np.log(3.0)
    say(f"  warning: no start within the {obj.budget:g} A/s budget down to k4/phi = {np.exp(th[-1]):.3g}")
    return th


@functools.partial(jax.jit, static_argnames=("space", "law", "branch", "cfg"))
def _growth(theta, probe, space, law, branch, cfg):
    """Tangent-growth rates [1/s] of the gains at θ on the probe batch (the descent's ``growth``),
    jitted once for every row with the same law, not once per row."""
    return eh.tangent_growth(space.gains(theta, None, law, branch), probe, cfg)


def training_config(s: TuneSettings) -> eh.SimConfig:
    """The loop the descent trains on: a segment of ``segment_length`` at ``dt`` with the controller
    at ``control_rate``, the training friction, and ``jax.checkpoint`` per controller period
    where the gradient is taken in reverse mode (``grad_mode = rev`` or L-BFGS)."""
    every = eh.SimConfig.control_every_for(s.control_rate, s.dt)
    return eh.SimConfig(T=s.segment_length, dt=s.dt, control_every=every, friction=s.train_friction, u_max=s.u_max,
                        checkpoint=s.grad_mode == "rev" or s.method == "lbfgs", delay=s.delay)


def tune(s: TuneSettings, out: Path, plant=eh.PlantParams(), friction=eh.FrictionParams(), chen=eh.ChenParams(),
         progress: bool = True, say=print, init: eh.Gains | None = None) -> dict:
    """Run the whole job and write gains.json, gains.csv, validation.{md,json}, tune_log.jsonl, figures.

    ``init`` (``--init``): every row starts from these gains (k0..k4 and φ) instead of the
    paper's placed design."""
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    train_cfg = training_config(s)
    eval_cfg = dataclasses.replace(train_cfg, checkpoint=False)  # training setting, no gradient
    hard_cfg = dataclasses.replace(validation_config(s.heldout_T, s.delay, s.plant), u_max=s.u_max)
    log_f = open(out / "tune_log.jsonl", "w")
    history_all = []

    def log(row):
        log_f.write(json.dumps(row) + "\n")
        log_f.flush()

    rows, validation, runs = [], [], []
    paper = eh.paper_placed_gains(plant)
    spec = load_spec(s.uncertainty) if s.uncertainty is not None else None
    if spec is not None:  # drawn plants, checked under the spec's own digital setting (noise, disturbance, 1e-5 s)
        drawn_cfg = dataclasses.replace(spec.digital.sim_config(s.heldout_T), u_max=s.u_max, delay=s.delay)
        drawn = spread(plant_batch(spec, s.heldout_plants, s.seed, "heldout", pool=s.heldout_segments, chen=chen))

        def on_drawn_plants(g):
            return failure_summary(eh.simulate_batch(g, drawn, drawn_cfg).metrics, spec.failure_rms_mm)
    for ci, cond in enumerate(conditions(s)):
        lo, hi = cond["M"]
        resample = None
        if spec is None:
            train, train_info = scenario_set(s.segments, s.seed, "train", cond["train_M"], plant=plant,
                                             friction=friction, chen=chen)
            val, _ = scenario_set(s.val_segments, s.seed, "val", cond["train_M"][:: max(1, len(cond["train_M"]) // 2)],
                                  plant=plant, friction=friction, chen=chen)
            probe, _ = scenario_set(2, s.seed, "train", [lo, hi], plant=plant, friction=friction, chen=chen)
            what = f"{s.segments} segments x 3 axes x {len(cond['train_M'])} M"
        else:
            # Training draws leave the sensor noise out and the chattering budget is measured on a fixed
            # nominal batch appended to each draw (Objective.n_budget): the budget then means what it means
            # in the nominal tables (Σ|Δu|/s of the nominal plant without noise).  Measured first: with the
            # budget on each noisy draw's mean, the current θ was over it on 9 of the 20 draws before the
            # descent stopped, and the row it left was sluggish (4.9 mm sweep mean, 91.5 % failures).
            nominal, _ = scenario_set(s.budget_segments, s.seed, "train", cond["train_M"], plant=plant,
                                      friction=friction, chen=chen)
            n_budget = int(nominal.chen0.shape[0])
            draw = lambda k: spread(with_budget_batch(  # noqa: E731
                plant_batch(spec, s.plants, s.seed, "train", k, pool=s.segments, chen=chen, noise=False), nominal))
            train, resample = draw(0), draw
            val = plant_batch(spec, s.val_plants, s.seed, "val", pool=max(2, s.val_segments), chen=chen, noise=False)
            probe = plant_batch(spec, 4, s.seed, "probe", pool=2, chen=chen, noise=False)
            what = (f"{s.plants} plants drawn from {s.uncertainty}, fresh each step, on {s.segments} segments, "
                    f"+ {n_budget} nominal for the chattering budget")
        ho_M = heldout_M(lo, hi, s.heldout_n_M, s.seed + ci, cond["train_M"])
        held, held_info = scenario_set(s.heldout_segments, s.seed, "heldout", ho_M, plant=plant, friction=friction,
                                       chen=chen)
        # every batch over every device (the held-out and probe batches had each run on one core)
        train, val, probe, held = spread(train), spread(val), spread(probe), spread(held)
        say(f"condition {ci}: M in [{lo:g}, {hi:g}] N, {train.chen0.shape[0]} training scenarios ({what}), "
            f"{len(held_info['M'])} held-out, method {s.method}")
        results, on_drawn = {}, {}
        for name, g in (("paper placed (sign)", paper), ("paper table (sign)", eh.paper_table_gains())):
            m = eh.simulate_batch(g, held, hard_cfg).metrics
            results[name] = (m, _summary(m, s.heldout_T))
            if spec is not None:
                on_drawn[name] = on_drawn_plants(g)
        contenders = {"paper placed (sign)": paper}
        start = None  # the row before, for the continuation
        for budget in sorted(s.budgets, reverse=True):
            law = _law(budget)
            branch = 0.0 if law == "sign" else s.branch
            # the sign row's descent follows the gradient of a smooth surrogate, the tanh law with its
            # layer tuned and the blended branch, and selects on the sign law itself (validation below).
            # Gradient-only from the paper design: 0.295 mm held-out in 47 s (40 steps) where the
            # smoothing descent on the sign law reached 0.689 mm.  Not after CEM (hybrid): from CEM's
            # sign-law θ the surrogate descent ended at 0.386 mm, the smoothing descent at 0.314 mm.
            #
            # auto: the sign row by the hybrid, the tanh rows by adam.  Gradient-only, the sign row
            # varied from 0.317 to 0.345 mm held-out (0.515 to 0.730 mm with the delay) between two
            # runs that differed only in float32 rounding (a refactor changed XLA's fusion), where the
            # tanh rows moved by under 1.5 %: the surrogate's path near the relay limit is fragile.
            method = _row_method(s.method, law)
            descent = "adam" if method == "hybrid" else method
            surrogate = law == "sign" and s.surrogate and method in ("adam", "sgd", "lbfgs")
            d_law, d_branch = ("tanh", s.branch) if surrogate else (law, branch)
            space = Space(s.space, s.complex_pair, plant, tune_phi=law != "sign")
            d_space = Space(s.space, s.complex_pair, plant, tune_phi=d_law != "sign")
            obj = Objective(space, train, train_cfg, s.weights, s.objective, switch=law, branch=branch, budget=budget,
                            alpha=s.cvar_alpha, n_budget=0 if spec is None else n_budget)
            d_obj = dataclasses.replace(obj, space=d_space, switch=d_law, branch=d_branch)
            # validation judges tracking with the row's own law, not the training constraint: with the
            # barrier, a validation split just over the budget is +inf, never improves, and stopped the
            # descent early while its training objective was still falling (measured)
            val_obj = dataclasses.replace(obj, scenarios=val, config=eval_cfg, budget=float("inf"), n_budget=0)
            n_law = len(space.names)  # the surrogate's θ ends with one more entry, log(k4/φ)
            validate = lambda th, vo=val_obj, n=n_law: evaluate(vo, th[:n], None, vo.scenarios)  # noqa: E731
            grow = functools.partial(_growth, probe=probe, space=d_space, law=d_law, branch=d_branch, cfg=eval_cfg)
            tag = f"b={_budget_label(budget)}"

            def tagged(row, ci=ci, tag=tag):
                row = {"condition": ci, "budget": tag, **row}
                history_all.append(row)
                log(row)

            t_row = time.perf_counter()
            warm = start is not None and s.continuation
            iters = s.warm_iters if warm else s.iters
            n_cem = iters if method == "cem" else (iters // 2 if method == "hybrid" else 0)
            g_start = start if warm else (init or paper).replace(phi=s.phi0 if init is None else init.phi)
            if g_start.switch == "sign":  # φ is unused by the sign law: start the layer at phi0
                g_start = g_start.replace(phi=s.phi0)
            theta = _feasible_start(obj, space.theta(g_start.replace(branch=branch)), say)
            if n_cem:
                # a warm start searches near the row before (CEM spread 0.3 instead of 1 in log space)
                theta, _ = cem(obj, theta, None, n_cem, population=s.population, seed=s.seed + ci, log=tagged,
                               progress=progress, sigma0=0.3 if warm else 1.0, resample=resample)
            if method != "cem":
                if surrogate:  # append log(k4/φ) at φ = phi0 (θ[n − 1] is log k4 in both spaces)
                    theta = np.append(theta, theta[n_law - 1] - np.log(s.phi0))
                theta, _ = descend(d_obj, theta, iters - n_cem, method=descent, lr=s.lr, estimator=s.estimator,
                                   grad_mode=s.grad_mode, smoothing=Smoothing(seed=s.seed + ci), growth=grow,
                                   validate=validate, log=tagged, progress=progress, it0=n_cem, resample=resample)
                theta = np.asarray(theta)[:n_law]
            g = space.gains(np.asarray(theta, np.float64), s.phi0, law)
            g = eh.Gains(**{k: float(getattr(g, k)) for k in ("k0", "k1", "k2", "k3", "k4", "phi")}, switch=law,
                         branch=branch)
            name = f"tuned, {tag} A/s ({law}{f', phi = {g.phi:.3g}' if law != 'sign' else ''})"
            m = eh.simulate_batch(g, held, hard_cfg).metrics
            results[name] = (m, _summary(m, s.heldout_T))
            contenders[name] = g
            start = g
            m_train = eh.simulate_batch(g, train, eval_cfg).metrics
            J_train = obj.from_metrics(m_train)  # the exported row's own law (not the surrogate's)
            m_rate, m_cost = m_train, m_train
            if obj.n_budget:  # the drawn plants (first draw) and the nominal budget batch apart
                m_cost = jax.tree_util.tree_map(lambda a: a[: -obj.n_budget], m_train)
                m_rate = jax.tree_util.tree_map(lambda a: a[-obj.n_budget:], m_train)
            train_rate = float(np.mean(np.asarray(m_rate.u_tv, np.float64)) / s.segment_length)
            metrics = {"train": {**_summary(m_cost, s.segment_length), "objective": float(J_train),
                                 "budget_rate_per_s": train_rate},
                       "heldout": results[name][1]}
            if spec is not None:
                on_drawn[name] = metrics["drawn_plants"] = on_drawn_plants(g)
            rows.append(row_from_gains(g, {**cond, "chattering_budget": None if not np.isfinite(budget) else budget},
                                       metrics, plant, theta=np.asarray(theta).tolist(), space=space.kind))
            r, p = results[name][1], results["paper placed (sign)"][1]
            say(f"  {tag} A/s ({law}): train {train_rate:.3f} A/s; held-out mean {1e3 * r['rms_mean']:.4f} mm "
                f"(p95 {1e3 * r['rms_p95']:.4f}, {r['n_diverged']} diverged) at {r['u_tv_per_s_mean']:.3f} A/s; "
                f"paper {1e3 * p['rms_mean']:.3f} mm -> {p['rms_mean'] / r['rms_mean']:.1f}x lower "
                f"({time.perf_counter() - t_row:.0f} s)")
            if spec is not None:
                d = on_drawn[name]
                say(f"  on {d['n']} drawn plants (hard friction, noise, disturbance, 1e-5 s): mean "
                    f"{d['rms_mean_mm']:.4f} mm, p99 {d['rms_p99_mm']:.3f} mm, {100 * d['failure_rate']:.1f} % fail")
        validation.append({"condition": ci, "M": cond["M"], "heldout_M": ho_M.tolist(),
                           "results": {k: v[1] for k, v in results.items()},
                           "per_scenario_rms": {k: np.asarray(v[0].rms_error).tolist() for k, v in results.items()},
                           "heldout": {k: held_info[k] for k in ("axis", "M", "segment")},
                           **({"drawn_plants": on_drawn} if spec is not None else {})})
        runs.append((held, held_info, contenders))
    log_f.close()

    provenance = {
        "plant": dataclasses.asdict(plant), "friction": dataclasses.asdict(friction), "chen": dataclasses.asdict(chen),
        "train": {"dt": s.dt, "control_rate_hz": s.control_rate, "delay_samples": s.delay, "friction": s.train_friction,
                  "plant": "paper",
                  "law": "per row (switch, phi)", "segment_length_s": s.segment_length, "segments": s.segments,
                  "seed": s.seed},
        "heldout": {"dt": hard_cfg.dt, "control_rate_hz": 1.0 / (hard_cfg.dt * hard_cfg.control_every),
                    "delay_samples": s.delay, "friction": "hard", "plant": s.plant, "law": "per row (switch, phi)",
                    "T_s": s.heldout_T,
                    "segments": s.heldout_segments, "seed": s.seed},
        "u_max": s.u_max,
        **({"uncertainty": {"spec": s.uncertainty, "digest": spec.digest, "tables": json.loads(spec.source),
                            "plants_per_step": s.plants, "val_plants": s.val_plants,
                            "heldout_plants": s.heldout_plants, "objective": s.objective,
                            "cvar_alpha": s.cvar_alpha}} if spec is not None else {}),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()
                     if k not in ("weights", "budgets")},
        "chattering_budgets": [_budget_label(b) for b in s.budgets],
        "weights": dataclasses.asdict(s.weights), "version": eh.__version__, "git_commit": _git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        # the CPU too: XLA compiles the descent's float32 kernels for it, and their rounding moves the
        # tuned rows from one CPU to another (README, Tuning)
        "jax": jax.__version__, "host": describe(), "wall_s": time.perf_counter() - t_start,
    }
    text = dumps_json(provenance, rows)
    table = json.loads(text)
    atomic_write_text(out / "gains.json", text)
    atomic_write_text(out / "gains.csv", to_csv(table))
    atomic_write_json(out / "validation.json", validation)
    atomic_write_text(out / "validation.md", _validation_md(validation, s.delay, s.plant))
    _figures(out, history_all, validation, runs, hard_cfg)
    return {"table": table, "validation": validation, "wall_s": time.perf_counter() - t_start}


def _validation_md(validation, delay: int = 0, plant: str = "paper") -> str:
    lines = ["# Held-out validation", "",
             f"On the {plant} plant{' (two chambers, reverse flow, cavitation, end stops)' if plant == 'physical' else ''}; "
             "each row with its own law (sign, or tanh with its φ), hard friction, 10 kHz ZOH over 1e-5 s RK4 steps, "
             f"±10 mA, {f'a computation delay of {delay} controller sample(s)' if delay else 'no computation delay'}, "
             "1 s segments on x, y, z; held-out Chen starts and M values (none used in training). RMS error in mm; "
             "b is the chattering budget on the training mean of Σ|Δu|/s.", ""]
    f = (lambda x: f"{1e3 * x:.4f}" if x is not None else "n/a")  # noqa: E731
    for v in validation:
        lines += [f"## Condition {v['condition']}: M in [{v['M'][0]:g}, {v['M'][1]:g}] N "
                  f"(held-out M: {', '.join(f'{m:.1f}' for m in v['heldout_M'])})", "",
                  "| gains | mean | p95 | worst | diverged | chattering Σ|Δu|/s [A/s] | time at limit | max x3/Ps |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in v["results"].items():
            lines.append(f"| {name} | {f(r['rms_mean'])} | {f(r['rms_p95'])} | {f(r['rms_max'])} | "
                         f"{r['n_diverged']}/{r['n']} | {r['u_tv_per_s_mean']:.3f} | {r['frac_u_limit_mean']:.3f} | "
                         f"{r['max_x3_over_Ps']:.2f} |")
        p = v["results"]["paper placed (sign)"]
        tuned = {k: r for k, r in v["results"].items() if k.startswith("tuned") and r["rms_mean"]}
        if p["rms_mean"] and tuned:
            lines += [""] + [f"Paper design mean ÷ {k}: **{p['rms_mean'] / r['rms_mean']:.1f}×**." for k, r in
                             tuned.items()] + [""]
        if "drawn_plants" in v:
            d0 = next(iter(v["drawn_plants"].values()))
            lines += ["", f"### On {d0['n']} plants drawn from the uncertainty spec (held-out stream)", "",
                      "Each a fresh draw of plant, friction, disturbance and sensor noise on a held-out Chen segment, "
                      "1 s, hard friction, 1e-5 s RK4, the nominal model in the controller. A run fails if it "
                      f"diverges or its RMS error exceeds {d0['failure_rms_mm']:g} mm.", "",
                      "| gains | mean [mm] | p99 [mm] | worst [mm] | failed |", "|---|---|---|---|---|"]
            lines += [f"| {k} | {d['rms_mean_mm']:.4f} | {d['rms_p99_mm']:.3f} | {d['rms_max_mm']:.3f} | "
                      f"{d['n_failed']}/{d['n']} ({100 * d['failure_rate']:.1f} %) |" for k, d in v["drawn_plants"].items()]
    return "\n".join(lines) + "\n"


def _figures(out: Path, history, validation, runs, hard_cfg) -> None:
    import matplotlib.pyplot as plt

    from .io import atomic_savefig
    from .plots import tracking_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    for key in dict.fromkeys((h["condition"], h["budget"]) for h in history):
        hs = [h for h in history if (h["condition"], h["budget"]) == key and "objective" in h and "stopped" not in h]
        ax.semilogy([h["iter"] for h in hs], [h["objective"] for h in hs], ".-", ms=3,
                    label=f"condition {key[0]}, {key[1]} A/s")
    ax.set_xlabel("iteration (CEM generation, then descent step)")
    ax.set_ylabel("training objective (best so far for CEM)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out / "objective.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for v in validation:
        for name, r in v["results"].items():
            if r["rms_mean"] is None:
                continue
            mk = "s" if name.startswith("paper") else "o"
            ax.loglog(r["u_tv_per_s_mean"], 1e3 * r["rms_mean"], mk, ms=7, label=f"c{v['condition']}: {name}")
    ax.set_xlabel("held-out chattering, mean Σ|Δu| per second [A/s]")
    ax.set_ylabel("held-out mean RMS error [mm]")
    ax.set_title("Pareto table: tracking against chattering (each row with its own law)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, out / "pareto.png", dpi=110)
    plt.close(fig)

    held, info, contenders = runs[0]
    names = [k for k in contenders if k.startswith("tuned")]
    first = validation[0]["per_scenario_rms"][names[0]]
    i = int(np.argsort(first)[len(info["M"]) // 2])  # median case of the first row
    one = jax.tree_util.tree_map(lambda a, ax: a if ax is None else a[i], held, eh.batch_in_axes(held),
                                 is_leaf=lambda a: a is None)
    cfg = hard_cfg.recording(hard_cfg.n_steps // 2000)
    shown = ["paper placed (sign)"] + list(dict.fromkeys([names[0], names[-1]]))
    trs = [(name, eh.simulate(contenders[name], one, cfg).trajectory) for name in shown]
    tracking_figure(out / "before_after.png", trs,
                    f"held-out case {i}: axis {'xyz'[info['axis'][i]]}, M = {info['M'][i]:.0f} N")
