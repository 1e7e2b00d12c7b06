"""``eha tune``: tune gains on training scenarios, validate with the hard sign on held-out ones.

Per condition (one M range, or one bucket of ``--schedule``):

1. training set: ``segments`` Chen starts (split ``train``) × axes x, y, z × ``n_M`` M values
   spread over the range; smoothed law (tanh), smooth friction, 10 kHz ZOH, ±10 mA, plant
   step ``dt`` (5e-5 s by default: ``eha bench`` found the tanh loop within 1 % up to 1e-4 s);
2. search (``cem``, ``adam`` or ``hybrid`` = cem then adam) from the paper's placed design;
   adam shrinks φ by stages and stops early on a separate validation split (``val``);
3. held-out validation — the number that matters: ``heldout`` starts × 3 axes × M values
   drawn at random in the range (never a training value), **hard sign**, hard friction,
   10 kHz ZOH over 1e-5 s plant steps, ±10 mA, 1 s; the same for the smoothed law, the
   paper's placed design and the table's raw gains.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

import ehajax as eh

from .io import atomic_write_json, atomic_write_text
from .objective import Objective, Weights, aggregate_costs, costs, scenario_set, spread
from .optimize import adam, cem
from .space import Space
from .table import dumps_json, row_from_gains, to_csv

__all__ = ["TuneSettings", "tune", "validation_config", "heldout_M", "METHODS"]

METHODS = ("adam", "cem", "cma", "hybrid")


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    method: str = "hybrid"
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
    phi_stages: tuple = (1e3, 3e2)
    lr: float = 0.05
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
    weights: Weights = Weights()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {METHODS}, got {self.method!r}")
        if self.method == "cma":
            raise ValueError("--method cma is not implemented; use cem (the population method) or hybrid")
        for k in ("iters", "segments", "n_M", "population", "heldout_segments", "heldout_n_M", "val_segments"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)!r}")
        lo, hi = self.M_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"--M-range must be LO,HI with LO < HI, got {self.M_range!r}")
        if self.schedule is not None and len(self.schedule) < 1:
            raise ValueError("--schedule needs at least one M value")
        if not all(p > 0 for p in self.phi_stages):
            raise ValueError("phi stages must be > 0")
        if self.segment_length <= 0 or self.heldout_T <= 0:
            raise ValueError("segment lengths must be > 0")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"--delay must be an integer >= 0 (controller samples), got {self.delay!r}")


def validation_config(T: float = 1.0, delay: int = 0) -> eh.SimConfig:
    """The held-out setting: 10 kHz ZOH over 1e-5 s RK4 steps, hard friction, ±10 mA, and a
    computation delay of ``delay`` controller samples."""
    return eh.SimConfig(T=T, dt=1e-5, control_every=10, friction="hard", u_max=0.01, delay=delay)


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


def _conditions(s: TuneSettings) -> list[dict]:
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


def tune(s: TuneSettings, out: Path, plant=eh.PlantParams(), friction=eh.FrictionParams(), chen=eh.ChenParams(),
         progress: bool = True, say=print) -> dict:
    """Run the whole job and write gains.json, gains.csv, validation.{md,json}, tune_log.jsonl, figures."""
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    space = Space(s.space, s.complex_pair, plant)
    every = eh.SimConfig.control_every_for(s.control_rate, s.dt)
    train_cfg = eh.SimConfig(T=s.segment_length, dt=s.dt, control_every=every, friction="smooth", u_max=s.u_max,
                             checkpoint=s.grad_mode == "rev", delay=s.delay)
    eval_cfg = dataclasses.replace(train_cfg, checkpoint=False)  # training setting, no gradient
    hard_cfg = dataclasses.replace(validation_config(s.heldout_T, s.delay), u_max=s.u_max)
    log_path = out / "tune_log.jsonl"
    log_f = open(log_path, "w")
    history_all = []

    def log(row):
        log_f.write(json.dumps(row) + "\n")
        log_f.flush()

    rows, validation, runs = [], [], []
    theta_paper = space.theta(eh.paper_placed_gains(plant))
    for ci, cond in enumerate(_conditions(s)):
        lo, hi = cond["M"]
        train, train_info = scenario_set(s.segments, s.seed, "train", cond["train_M"], plant=plant,
                                         friction=friction, chen=chen)
        val, _ = scenario_set(s.val_segments, s.seed, "val", cond["train_M"][:: max(1, len(cond["train_M"]) // 2)],
                              plant=plant, friction=friction, chen=chen)
        ho_M = heldout_M(lo, hi, s.heldout_n_M, s.seed + ci, cond["train_M"])
        held, held_info = scenario_set(s.heldout_segments, s.seed, "heldout", ho_M, plant=plant, friction=friction,
                                       chen=chen)
        obj = Objective(space, spread(train), train_cfg, s.weights, s.objective)
        val_obj = Objective(space, spread(val), eval_cfg, s.weights, s.objective)
        val_jit = jax.jit(val_obj.of_scenarios)
        val_fn = lambda th, phi: val_jit(th, phi, val_obj.scenarios)  # noqa: E731
        say(f"condition {ci}: M in [{lo:g}, {hi:g}] N, {obj.n} training scenarios ({s.segments} segments x 3 axes x "
            f"{len(cond['train_M'])} M), {len(held_info['M'])} held-out, method {s.method}")

        def tagged(row, ci=ci):
            row = {"condition": ci, **row}
            history_all.append(row)
            log(row)

        theta = theta_paper
        n_cem = s.iters if s.method == "cem" else (s.iters // 2 if s.method == "hybrid" else 0)
        if n_cem:
            theta, _ = cem(obj, theta, s.phi_stages[0], n_cem, population=s.population, seed=s.seed + ci,
                           log=tagged, progress=progress)
        if s.method in ("adam", "hybrid"):
            n_adam = s.iters - n_cem
            theta, _ = adam(obj, theta, s.phi_stages, n_adam, lr=s.lr, grad_mode=s.grad_mode, validate=val_fn,
                            log=tagged, progress=progress, it0=n_cem)
        phi = float(s.phi_stages[-1] if s.method in ("adam", "hybrid") else s.phi_stages[0])
        g_smooth = space.gains(np.asarray(theta, np.float64), phi, "tanh")
        g_smooth = eh.Gains(**{k: float(getattr(g_smooth, k)) for k in ("k0", "k1", "k2", "k3", "k4", "phi")},
                            switch="tanh")
        g_hard = g_smooth.replace(switch="sign")
        contenders = {"tuned (sign)": g_hard, "tuned (tanh)": g_smooth,
                      "paper placed (sign)": eh.paper_placed_gains(plant),
                      "paper table (sign)": eh.paper_table_gains()}
        res = {}
        for name, g in contenders.items():
            m = eh.simulate_batch(g, held, hard_cfg).metrics
            res[name] = (m, _summary(m, s.heldout_T))
        m_train = eh.simulate_batch(g_smooth, train, eval_cfg).metrics
        J_train = aggregate_costs(costs(m_train, eval_cfg, s.weights), s.objective)
        metrics = {"train": {**_summary(m_train, s.segment_length), "objective": float(J_train)},
                   "heldout_hard": res["tuned (sign)"][1], "heldout_smooth": res["tuned (tanh)"][1]}
        rows.append(row_from_gains(g_hard, dict(cond), metrics, plant, theta=np.asarray(theta).tolist(),
                                   space=space.kind))
        validation.append({"condition": ci, "M": cond["M"], "heldout_M": ho_M.tolist(),
                           "results": {k: v[1] for k, v in res.items()},
                           "per_scenario_rms": {k: np.asarray(v[0].rms_error).tolist() for k, v in res.items()},
                           "heldout": {k: held_info[k] for k in ("axis", "M", "segment")}})
        runs.append((held, held_info, contenders))
        r = res["tuned (sign)"][1]
        p = res["paper placed (sign)"][1]
        say(f"  held-out hard sign: tuned mean {1e3 * r['rms_mean']:.4f} mm (p95 {1e3 * r['rms_p95']:.4f}, worst "
            f"{1e3 * r['rms_max']:.4f}, {r['n_diverged']} diverged) vs paper {1e3 * p['rms_mean']:.3f} mm "
            f"-> {p['rms_mean'] / r['rms_mean']:.1f}x lower")
    log_f.close()

    provenance = {
        "plant": dataclasses.asdict(plant), "friction": dataclasses.asdict(friction), "chen": dataclasses.asdict(chen),
        "train": {"dt": s.dt, "control_rate_hz": s.control_rate, "delay_samples": s.delay, "friction": "smooth",
                  "law": "tanh",
                  "segment_length_s": s.segment_length, "segments": s.segments, "seed": s.seed},
        "heldout": {"dt": hard_cfg.dt, "control_rate_hz": 1.0 / (hard_cfg.dt * hard_cfg.control_every),
                    "delay_samples": s.delay,
                    "friction": "hard", "law": "sign", "T_s": s.heldout_T, "segments": s.heldout_segments,
                    "seed": s.seed},
        "u_max": s.u_max, "settings": {k: v for k, v in dataclasses.asdict(s).items() if k != "weights"},
        "weights": dataclasses.asdict(s.weights), "version": eh.__version__, "git_commit": _git_commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "jax": jax.__version__, "wall_s": time.perf_counter() - t_start,
    }
    text = dumps_json(provenance, rows)
    table = json.loads(text)
    atomic_write_text(out / "gains.json", text)
    atomic_write_text(out / "gains.csv", to_csv(table))
    atomic_write_json(out / "validation.json", validation)
    atomic_write_text(out / "validation.md", _validation_md(validation, s.delay))
    _figures(out, history_all, validation, runs, hard_cfg)
    return {"table": table, "validation": validation, "wall_s": time.perf_counter() - t_start}


def _validation_md(validation, delay: int = 0) -> str:
    lines = ["# Held-out validation", "",
             "Hard sign law unless noted, hard friction, 10 kHz ZOH over 1e-5 s RK4 steps, ±10 mA, "
             f"{f'a computation delay of {delay} controller sample(s)' if delay else 'no computation delay'}, "
             "1 s segments on x, y, z; held-out Chen starts and M values (none used in training). RMS error in mm.", ""]
    for v in validation:
        lines += [f"## Condition {v['condition']}: M in [{v['M'][0]:g}, {v['M'][1]:g}] N "
                  f"(held-out M: {', '.join(f'{m:.1f}' for m in v['heldout_M'])})", "",
                  "| gains | mean | p95 | worst | diverged | chattering Σ|Δu|/s [A/s] | time at limit | max x3/Ps |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in v["results"].items():
            f = (lambda x: f"{1e3 * x:.4f}" if x is not None else "n/a")
            lines.append(f"| {name} | {f(r['rms_mean'])} | {f(r['rms_p95'])} | {f(r['rms_max'])} | "
                         f"{r['n_diverged']}/{r['n']} | {r['u_tv_per_s_mean']:.2f} | {r['frac_u_limit_mean']:.3f} | "
                         f"{r['max_x3_over_Ps']:.2f} |")
        t, p, sm = v["results"]["tuned (sign)"], v["results"]["paper placed (sign)"], v["results"]["tuned (tanh)"]
        if t["rms_mean"] and p["rms_mean"]:
            lines += ["", f"Paper design mean ÷ tuned mean: **{p['rms_mean'] / t['rms_mean']:.1f}×**. "
                      f"Smooth-to-hard gap (tuned sign − tuned tanh, mean): "
                      f"{1e3 * (t['rms_mean'] - sm['rms_mean']):+.4f} mm.", ""]
    return "\n".join(lines) + "\n"


def _figures(out: Path, history, validation, runs, hard_cfg) -> None:
    import matplotlib.pyplot as plt

    from .io import atomic_savefig
    from .plots import tracking_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    for ci in sorted({h["condition"] for h in history}):
        hs = [h for h in history if h["condition"] == ci and "objective" in h and "stopped" not in h]
        ax.semilogy([h["iter"] for h in hs], [h["objective"] for h in hs], ".-", ms=3, label=f"condition {ci}")
    ax.set_xlabel("iteration (CEM generation, then adam step)")
    ax.set_ylabel("training objective (best so far for CEM)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out / "objective.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 5))
    for v in validation:
        h = 1e3 * np.asarray(v["per_scenario_rms"]["tuned (sign)"])
        sm = 1e3 * np.asarray(v["per_scenario_rms"]["tuned (tanh)"])
        ax.scatter(sm, h, s=10, label=f"condition {v['condition']}")
    lim = ax.get_xlim()[0], max(ax.get_xlim()[1], ax.get_ylim()[1])
    ax.plot(lim, lim, "k--", lw=0.8, label="hard = smooth")
    ax.set_xlabel("held-out RMS, smoothed law (tanh) [mm]")
    ax.set_ylabel("held-out RMS, hard sign [mm]")
    ax.set_title("tuned gains: hard vs smooth, per held-out scenario", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, out / "heldout_hard_vs_smooth.png", dpi=110)
    plt.close(fig)

    held, info, contenders = runs[0]
    i = int(np.argsort(validation[0]["per_scenario_rms"]["tuned (sign)"])[len(info["M"]) // 2])  # median case
    one = jax.tree_util.tree_map(lambda a, ax: a if ax is None else a[i], held, eh.batch_in_axes(held),
                                 is_leaf=lambda a: a is None)
    cfg = hard_cfg.recording(hard_cfg.n_steps // 2000)
    trs = [(f"{name}", eh.simulate(contenders[name], one, cfg).trajectory)
           for name in ("paper placed (sign)", "tuned (sign)")]
    tracking_figure(out / "before_after.png", trs,
                    f"held-out case {i}: axis {'xyz'[info['axis'][i]]}, M = {info['M'][i]:.0f} N (median tuned RMS)")
