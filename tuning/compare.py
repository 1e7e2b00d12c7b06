"""``eha methods``: the search methods side by side on one row of the Pareto table.

Each method tunes the same row (one chattering budget, the default training problem, from the
paper's placed design) into ``OUT/<method>/`` with ``eha tune``'s own code, and the table
compares what each reached on the held-out set against what it cost: wall time and primal
trajectory-seconds simulated (a CEM generation is P·B runs; a smoothing estimate 2N + 1; a
pathwise jacfwd pass counts once although its 6 tangents make it about 4x a forward run on this problem; line
search trials count once each).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

import jax

from .io import atomic_write_json, atomic_write_text
from .tune import TuneSettings, tune

__all__ = ["compare", "CANDIDATES"]

#: name -> (output folder, TuneSettings changes)
CANDIDATES = {
    "cem": ("cem", dict(method="cem")),
    "hybrid (cem, then adam, auto gradients)": ("hybrid", dict(method="hybrid")),
    "adam (auto gradients, the default)": ("adam", dict(method="adam")),
    "adam + smoothing": ("adam_smoothing", dict(method="adam", estimator="smoothing")),
    "adam + pathwise": ("adam_pathwise", dict(method="adam", estimator="pathwise")),
    "adam on the sign law itself (auto: smoothing)": ("adam_sign", dict(method="adam", surrogate=False)),
    "sgd + smoothing": ("sgd_smoothing", dict(method="sgd", estimator="smoothing")),
    "lbfgs (pathwise, zoom line search)": ("lbfgs", dict(method="lbfgs")),
}


@contextlib.contextmanager
def compiling():
    """Yields a dict whose ``"s"`` is, once the block ends, the seconds XLA spent compiling in it."""
    out = {"s": 0.0}

    def listen(event, secs, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            out["s"] += secs

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield out
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def compare(budget: float, iters: dict, out: Path, base: TuneSettings = TuneSettings(), names=None,
            progress: bool = False, say=print) -> list[dict]:
    """Tune the ``budget`` row with each candidate (``iters[name]`` iterations); write methods.md/json."""
    rows = []
    for name in names or CANDIDATES:
        if budget != float("inf") and CANDIDATES[name][1].get("surrogate") is False:
            continue  # the surrogate is the sign row's: at a finite budget this is plain adam again
        slug, changes = CANDIDATES[name]
        s = dataclasses.replace(base, budgets=(budget,), iters=iters.get(name, base.iters), **changes)
        say(f"{name}: {s.iters} iterations")
        with compiling() as comp:
            r = tune(s, out / slug, progress=progress, say=lambda m: say("  " + m))
        log = [json.loads(line) for line in (out / slug / "tune_log.jsonl").read_text().splitlines()]
        cem_s = max((h["traj_s"] for h in log if h["method"] == "cem" and "traj_s" in h), default=0.0)
        desc_s = max((h["traj_s"] for h in log if h["method"] != "cem" and "traj_s" in h), default=0.0)
        final = next((h for h in log if h.get("final")), {})
        cem_wall = sum(h.get("s", 0.0) for h in log if h["method"] == "cem")  # the first one includes its compilation
        row = r["table"]["rows"][0]
        held, train = row["metrics"]["heldout"], row["metrics"]["train"]
        rows.append({"method": name, "folder": slug, "iters": s.iters, "wall_s": r["wall_s"], "compile_s": comp["s"],
                     "cem_wall_s": cem_wall,
                     "traj_s": cem_s + desc_s,
                     "train_objective": train["objective"], "train_u_tv_per_s": train["u_tv_per_s_mean"],
                     "heldout_rms_mm": 1e3 * held["rms_mean"], "heldout_u_tv_per_s": held["u_tv_per_s_mean"],
                     "validation_start": final.get("validation_start"), "validation_end": final.get("validation_end"),
                     "accepted_steps": final.get("accepted_steps"),
                     "descent_steps": sum(1 for h in log if "accepted" in h)})
    atomic_write_json(out / "methods.json", {"budget": budget, "rows": rows})
    atomic_write_text(out / "methods.md", _markdown(budget, rows))
    return rows


def _markdown(budget: float, rows: list[dict]) -> str:
    b = "inf (sign law)" if budget == float("inf") else f"{budget:g} A/s (tanh, φ tuned)"
    lines = [f"# Search methods on one row: chattering budget {b}", "",
             "Default training problem (8 segments x 3 axes x 3 M, 0.5 s, smooth friction, 10 kHz, ±10 mA), from "
             "the paper's placed design; held-out with the row's law, hard friction, 1e-5 s steps, 1 s.  "
             "Trajectory-seconds are primal runs (tuning/compare.py says how each method is counted).  The methods ran "
             "in this order in one process, sharing compiled programs: each program was compiled by the first "
             "method that ran it.", "",
             "| method | iterations | wall [s] | of it, compiling [s] | of it, CEM generations [s] | trajectory-s | "
             "train objective | held-out RMS [mm] | held-out Σ|Δu|/s | descent steps accepted |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        acc = "—" if not r["descent_steps"] else f"{r['accepted_steps']}/{r['descent_steps']}"
        cw = f"{r['cem_wall_s']:.0f}" if r["cem_wall_s"] else "—"
        lines.append(f"| {r['method']} | {r['iters']} | {r['wall_s']:.0f} | {r['compile_s']:.0f} | {cw} | {r['traj_s']:.0f} | "
                     f"{r['train_objective']:.4f} | {r['heldout_rms_mm']:.4f} | {r['heldout_u_tv_per_s']:.3f} | {acc} |")
    return "\n".join(lines) + "\n"
