"""A sweep's per-sample results → ``summary.json``, ``summary.md`` and ``samples.csv``.

The runner (:mod:`tuning.sweep`) fills, per gain table j, arrays ``t{j}_<metric>`` over samples
(the columns of :data:`SAMPLE_METRICS`) and ``t{j}_elasticity`` (samples × :data:`SENS_GAINS`);
this module only reads them, as the figures (:mod:`tuning.plots`) do.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools

import numpy as np

from .table import gains_json

__all__ = ["SAMPLE_METRICS", "SENS_GAINS", "failed", "summarise", "rank_correlation", "samples_csv", "markdown"]

SAMPLE_METRICS = ("rms_mm", "max_err_mm", "diverged", "frac_u_limit", "max_x3_over_Ps", "u_rms_mA", "u_tv_per_s",
                  "max_abs_x1_mm", "min_chamber_pressure_MPa", "max_chamber_pressure_MPa")
SENS_GAINS = ("k0", "k1", "k2", "k3", "k4")


def failed(spec, results: dict, j: int) -> np.ndarray:
    """Per-sample failure of table ``j``: diverged, or RMS above ``[failure] rms_mm``."""
    return results[f"t{j}_diverged"].astype(bool) | (results[f"t{j}_rms_mm"] > spec.failure_rms_mm)


def _stats(v: np.ndarray) -> dict | None:
    if v.size == 0:
        return None
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "worst": float(v.max())}


def _extreme(v: np.ndarray, f) -> float | None:
    """f (min or max) of the finite values, None if there are none (the paper plant's pressures)."""
    v = v[np.isfinite(v)]
    return float(f(v)) if v.size else None


def _params_of(draws: dict, i: int, names) -> dict:
    return {k: float(draws[k][i]) for k in names}


def summarise(spec, sources, draws, results: dict, n: int, worst: int = 5) -> dict:
    """summary.json: per table the RMS statistics over samples that did not diverge, the
    failure rate (diverged, or RMS above ``[failure] rms_mm``), diverged samples listed with
    their parameters, the worst cases, and sensitivities; then a paired comparison."""
    names = spec.uncertain
    tables = {}
    for j, src in enumerate(sources):
        r = {k: results[f"t{j}_{k}"] for k in SAMPLE_METRICS}
        div = r["diverged"].astype(bool)
        ok = ~div
        rms = r["rms_mm"]
        fail = failed(spec, results, j)
        order = np.argsort(np.where(ok, rms, -np.inf))[::-1][: min(worst, int(ok.sum()))]
        el = results[f"t{j}_elasticity"]
        have = np.isfinite(el).all(1)
        sens = None
        if have.any():
            e = el[have]
            dom = np.argmax(np.abs(e), 1)
            sens = {
                "n": int(have.sum()),
                "per_gain": {g: {"median": float(np.median(e[:, i])), "mean_abs": float(np.abs(e[:, i]).mean()),
                                 "p05": float(np.percentile(e[:, i], 5)), "p95": float(np.percentile(e[:, i], 95)),
                                 "dominant_fraction": float((dom == i).mean())} for i, g in enumerate(SENS_GAINS)},
                # "where": the rank correlation of each gain's elasticity with each uncertain value
                "rank_correlation": {p: {g: rank_correlation(draws[p][:n][have], e[:, i]) for i, g in enumerate(SENS_GAINS)}
                                     for p in names},
            }
        tables[src.label] = {
            "origin": src.origin, "gains": gains_json(src.gains),
            "n": int(n), "n_diverged": int(div.sum()), "diverged_rate": float(div.mean()),
            "n_failed": int(fail.sum()), "failure_rate": float(fail.mean()),
            "rms_mm": _stats(rms[ok]), "max_err_mm": _stats(r["max_err_mm"][ok]),
            "frac_u_limit_mean": float(r["frac_u_limit"][ok].mean()) if ok.any() else None,
            "max_x3_over_Ps_worst": float(r["max_x3_over_Ps"][ok].max()) if ok.any() else None,
            "max_abs_x1_mm": _stats(r["max_abs_x1_mm"][ok]),
            "min_chamber_pressure_MPa": _extreme(r["min_chamber_pressure_MPa"][ok], np.min),
            "max_chamber_pressure_MPa": _extreme(r["max_chamber_pressure_MPa"][ok], np.max),
            "diverged_samples": [{"sample": int(i), **_params_of(draws, i, names)} for i in np.flatnonzero(div)[:50]],
            "worst_cases": [{"sample": int(i), "rms_mm": float(rms[i]), **_params_of(draws, i, names)} for i in order],
            "rms_rank_correlation": {p: rank_correlation(draws[p][:n][ok], rms[ok]) for p in names},
            "sensitivity": sens,
        }
    comparison = {}
    for i, j in itertools.combinations(range(len(sources)), 2):  # every pair, on the same samples
        a, b = results[f"t{i}_rms_mm"], results[f"t{j}_rms_mm"]
        ok = ~(results[f"t{i}_diverged"].astype(bool) | results[f"t{j}_diverged"].astype(bool))
        comparison[f"{sources[j].label} vs {sources[i].label}"] = {
            "n_both_finite": int(ok.sum()),
            "fraction_better": float((b[ok] < a[ok]).mean()) if ok.any() else None,
            "median_rms_ratio": float(np.median(b[ok] / a[ok])) if ok.any() else None,
        }
    return {"schema": "ehajax.sweep-summary/1", "samples": int(n), "segments": spec.segments,
            "segment_length_s": spec.length, "method": spec.method, "failure_rms_mm": spec.failure_rms_mm,
            "digital": dataclasses.asdict(spec.digital), "spec_digest": spec.digest,
            "uncertain": {q.name: q.describe() for q in spec.quantities if q.dist is not None},
            "fixed": {q.name: q.a for q in spec.quantities if q.dist is None},
            "tables": tables, "comparison": comparison}


def rank_correlation(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman rank correlation (ties broken by order), or None when undefined."""
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def samples_csv(spec, sources, draws, results, n) -> str:
    """samples.csv: one row per sample and table (a diverged row leaves its metrics empty)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = spec.uncertain
    w.writerow(["sample", "gains", *names, *SAMPLE_METRICS, "failed", *(f"elasticity_{g}" for g in SENS_GAINS)])
    for j, src in enumerate(sources):
        r = {k: results[f"t{j}_{k}"] for k in SAMPLE_METRICS}
        el = results[f"t{j}_elasticity"]
        fail = failed(spec, results, j)
        for i in range(n):
            div = bool(r["diverged"][i])
            mets = ["" if (div or not np.isfinite(r[k][i])) and k != "diverged" else int(div) if k == "diverged"
                    else f"{r[k][i]:.6g}" for k in SAMPLE_METRICS]
            w.writerow([i, src.label, *(f"{draws[p][i]:.6g}" for p in names), *mets, int(fail[i]),
                        *("" if not np.isfinite(v) else f"{v:.4g}" for v in el[i])])
    return buf.getvalue()


def markdown(summary: dict) -> str:
    """summary.md from :func:`summarise`'s dict."""
    t = summary["tables"]
    fmt = lambda v: "–" if v is None else f"{v:.4g}"  # noqa: E731
    lines = [f"# Sweep: {summary['samples']} samples × {summary['segments']} Chen segments × "
             f"{summary['segment_length_s']:g} s ({summary['method']})", "",
             f"Digital controller: {summary['digital']['rate_hz']:g} Hz, delay {summary['digital']['delay']} sample(s), "
             f"u_max {summary['digital']['u_max']} A, dt {summary['digital']['dt']:g} s, friction "
             f"{summary['digital']['friction']}, {summary['digital'].get('plant', 'paper')} plant.  Failure: diverged "
             f"or RMS > {summary['failure_rms_mm']:g} mm.", "",
             "| gains | mean RMS [mm] | p50 | p95 | p99 | worst | failure rate | diverged | worst max abs(x1) [mm] | "
             "worst max abs(x3)/Ps | chamber pressures [MPa] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, s in t.items():
        r = s["rms_mm"] or dict.fromkeys(("mean", "p50", "p95", "p99", "worst"))
        x1 = (s.get("max_abs_x1_mm") or {}).get("worst")
        lo, hi = s.get("min_chamber_pressure_MPa"), s.get("max_chamber_pressure_MPa")
        pr = "–" if lo is None else f"{lo:.4g} .. {hi:.4g}"
        lines.append(f"| {label} | {fmt(r['mean'])} | {fmt(r['p50'])} | {fmt(r['p95'])} | {fmt(r['p99'])} | "
                     f"{fmt(r['worst'])} | {100 * s['failure_rate']:.1f} % | {s['n_diverged']} | {fmt(x1)} | "
                     f"{fmt(s['max_x3_over_Ps_worst'])} | {pr} |")
    for k, c in summary["comparison"].items():
        if c["fraction_better"] is not None:
            lines.append(f"\n{k}: better on {100 * c['fraction_better']:.1f} % of {c['n_both_finite']} paired samples, "
                         f"median RMS ratio {c['median_rms_ratio']:.3g}.")
    lines.append("\nUncertain: " + "; ".join(f"{k} ~ {v}" for k, v in summary["uncertain"].items()) + ".")
    for label, s in t.items():
        if s["sensitivity"]:
            pg = s["sensitivity"]["per_gain"]
            lines.append(f"\nSensitivity of {label} (∂log RMS/∂log k, {s['sensitivity']['n']} samples, median "
                         f"[p05, p95]): " + ", ".join(f"{g} {v['median']:+.2f} [{v['p05']:+.2f}, {v['p95']:+.2f}]"
                                                       for g, v in pg.items()) + ".")
    return "\n".join(lines) + "\n"
