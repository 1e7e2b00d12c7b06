"""Figures (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .host import summary  # noqa: E402
from .io import atomic_savefig  # noqa: E402
from .sweep_summary import SENS_GAINS, failed, rank_correlation  # noqa: E402

__all__ = ["tracking_figure", "sweep_figures"]


def tracking_figure(path, runs, title: str, supply: float | None = None, stroke: float | None = None) -> None:
    """Reference and position, error, control current; one column per run.  Runs on the
    physical plant (``Trajectory.pressures``) get a fourth row: P1 and P2 against time, with
    the supply pressure ``supply`` [Pa] and tank drawn when given; ``stroke`` [m] draws the end stops.

    Args:
        runs: list of ``(label, Trajectory)``.
    """
    rows = 4 if any(tr.pressures is not None for _, tr in runs) else 3
    fig, axes = plt.subplots(rows, len(runs), figsize=(6 * len(runs), 2.7 * rows), sharex=True, squeeze=False)
    for j, (label, tr) in enumerate(runs):
        t = np.asarray(tr.t)
        r, x1 = np.asarray(tr.ref[:, 0]), np.asarray(tr.x[:, 0])
        ax = axes[:, j]
        ax[0].plot(t, 1e3 * r, "k--", lw=1.2, label="reference r")
        ax[0].plot(t, 1e3 * x1, lw=1.0, label="position x1")
        if stroke is not None and tr.pressures is not None:
            for sgn in (1, -1):
                ax[0].axhline(sgn * 1e3 * stroke, color="0.4", lw=0.8, ls=":", label="end stops" if sgn > 0 else None)
        ax[0].set_ylabel("position [mm]")
        ax[0].legend(loc="upper right", fontsize=8)
        ax[0].set_title(label, fontsize=10)
        ax[1].plot(t, 1e3 * (x1 - r), lw=1.0, color="tab:red")
        ax[1].set_ylabel("error x1 − r [mm]")
        ax[2].plot(t, 1e3 * np.asarray(tr.u), lw=0.3, color="tab:green")
        ax[2].set_ylabel("current u [mA]")
        if tr.pressures is not None:
            pr = np.asarray(tr.pressures)
            ax[3].plot(t, 1e-6 * pr[:, 0], lw=0.8, label="P1")
            ax[3].plot(t, 1e-6 * pr[:, 1], lw=0.8, label="P2")
            if supply is not None:
                ax[3].axhline(1e-6 * supply, color="k", lw=0.8, ls="--", label="supply Ps")
            ax[3].axhline(0.0, color="0.4", lw=0.8, ls=":")
            ax[3].set_ylabel("chamber pressure [MPa]")
            ax[3].legend(loc="upper right", fontsize=8)
        ax[-1].set_xlabel("time [s]")
        for a in ax:
            a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _ecdf(ax, v, **kw):
    v = np.sort(v)
    ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", **kw)


def sweep_figures(out, spec, sources, draws, results, n) -> None:
    """Figures of a sweep (``tuning.sweep``): ECDF, error against each uncertain value, failure
    map, paired comparison, sensitivities.  Diverged samples are drawn apart, never as numbers."""
    from pathlib import Path

    out = Path(out)
    names = spec.uncertain
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rms = [results[f"t{j}_rms_mm"] for j in range(len(sources))]
    div = [results[f"t{j}_diverged"].astype(bool) for j in range(len(sources))]
    fails = [failed(spec, results, j) for j in range(len(sources))]
    thr = spec.failure_rms_mm

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for j, s in enumerate(sources):
        ok = ~div[j]
        if ok.any():
            _ecdf(ax, rms[j][ok], color=colors[j % 10],
                  label=f"{s.label} (mean {rms[j][ok].mean():.3g} mm, {int(div[j].sum())} diverged)")
    ax.axvline(thr, color="k", ls="--", lw=1, label=f"failure threshold {thr:g} mm")
    ax.set_xscale("log")
    ax.set_xlabel("RMS tracking error per sample [mm]")
    ax.set_ylabel("fraction of samples")
    ax.set_title(f"ECDF over {n} samples ({spec.segments} × {spec.length:g} s Chen segments each)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    atomic_savefig(fig, out / "ecdf.png", dpi=110)
    plt.close(fig)

    if names:
        cols = min(4, len(names))
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False)
        for a, p in zip(axes.flat, names):
            x = draws[p][:n]
            for j, s in enumerate(sources):
                ok = ~div[j]
                a.scatter(x[ok], rms[j][ok], s=2, alpha=0.35, lw=0, color=colors[j % 10], label=s.label)
                if div[j].any():
                    top = max(float(np.max(rms[j][ok])) if ok.any() else thr, thr) * 2
                    a.scatter(x[div[j]], np.full(int(div[j].sum()), top), marker="x", color=colors[j % 10], s=12)
            a.axhline(thr, color="k", ls="--", lw=0.8)
            a.set_yscale("log")
            a.set_xlabel(p, fontsize=8)
            a.tick_params(labelsize=7)
            a.grid(alpha=0.3)
        for a in axes.flat[len(names):]:
            a.set_visible(False)
        axes[0, 0].set_ylabel("RMS error [mm]")
        axes[0, 0].legend(fontsize=7, markerscale=3)
        fig.suptitle("RMS error against each uncertain value (× at the top: diverged; dashed: failure threshold)",
                     fontsize=10)
        fig.tight_layout()
        atomic_savefig(fig, out / "error_vs_params.png", dpi=80)
        plt.close(fig)

    if len(names) >= 2:
        fig, axes = plt.subplots(1, len(sources), figsize=(5 * len(sources), 4.2), squeeze=False)
        for j, (a, s) in enumerate(zip(axes[0], sources)):
            ok = ~div[j]
            corr = [abs(_rank(draws[p][:n][ok], rms[j][ok])) for p in names]
            px, py = (names[i] for i in np.argsort(corr)[::-1][:2])
            fail = fails[j] & ok
            x, y = draws[px][:n], draws[py][:n]
            a.scatter(x[ok & ~fail], y[ok & ~fail], s=5, color="tab:green", alpha=0.5, label="ok", rasterized=True)
            a.scatter(x[fail], y[fail], s=7, color="tab:red", alpha=0.7, label=f"RMS > {thr:g} mm", rasterized=True)
            a.scatter(x[div[j]], y[div[j]], s=14, marker="x", color="k", label="diverged")
            a.set_xlabel(px)
            a.set_ylabel(py)
            a.set_title(f"{s.label}: failure rate {100 * fails[j].mean():.1f} %", fontsize=10)
            a.legend(fontsize=7)
            a.grid(alpha=0.3)
        fig.suptitle("Failure map over the two values most rank-correlated with RMS error", fontsize=10)
        fig.tight_layout()
        atomic_savefig(fig, out / "failure_map.png", dpi=100)
        plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    a = axes[0]
    if len(sources) > 1:
        for j in range(1, len(sources)):
            ok = ~(div[0] | div[j])
            a.scatter(rms[0][ok], rms[j][ok], s=4, alpha=0.4, color=colors[j % 10], label=sources[j].label,
                      rasterized=True)
        lim = [min(float(np.min(r[~d])) for r, d in zip(rms, div) if (~d).any()),
               max(float(np.max(r[~d])) for r, d in zip(rms, div) if (~d).any())]
        a.plot(lim, lim, "k--", lw=0.8, label="equal")
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel(f"RMS of {sources[0].label} [mm]")
        a.set_ylabel("RMS of the other table, same sample [mm]")
        a.legend(fontsize=8)
        a.set_title("paired: each point is one sample", fontsize=10)
    else:
        a.set_visible(False)
    a.grid(alpha=0.3, which="both")
    a = axes[1]
    keys = ("mean", "p95", "p99", "worst")
    w = 0.8 / len(sources)
    for j, s in enumerate(sources):
        ok = ~div[j]
        v = rms[j][ok]
        vals = [v.mean(), np.percentile(v, 95), np.percentile(v, 99), v.max()] if v.size else [0] * 4
        a.bar(np.arange(4) + j * w, vals, w, color=colors[j % 10],
              label=f"{s.label}: failure {100 * fails[j].mean():.1f} %")
    a.set_xticks(np.arange(4) + 0.4 - w / 2, keys)
    a.set_yscale("log")
    a.set_ylabel("RMS error [mm]")
    a.legend(fontsize=8)
    a.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Gain tables on the identical {n} samples", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, out / "comparison.png", dpi=100)
    plt.close(fig)

    els = [results[f"t{j}_elasticity"] for j in range(len(sources))]
    if any(np.isfinite(e).all(1).any() for e in els):
        fig, axes = plt.subplots(1, 1 + len(sources), figsize=(5 + 4.5 * len(sources), 4.2), squeeze=False)
        a = axes[0, 0]
        w = 0.8 / len(sources)
        for j, s in enumerate(sources):
            e = els[j][np.isfinite(els[j]).all(1)]
            if e.size:
                bp = a.boxplot(e, positions=np.arange(5) + j * w, widths=w * 0.9, patch_artist=True, showfliers=False)
                for b in bp["boxes"]:
                    b.set_facecolor(colors[j % 10])
                a.plot([], [], color=colors[j % 10], lw=6, label=f"{s.label} ({len(e)} samples)")
        a.axhline(0, color="k", lw=0.8)
        a.set_xticks(np.arange(5) + 0.4 - w / 2, SENS_GAINS)
        a.set_ylabel("∂ log RMS / ∂ log k  (central differences)")
        a.legend(fontsize=8)
        a.set_title("which gain matters", fontsize=10)
        for j, s in enumerate(sources):
            a = axes[0, 1 + j]
            have = np.isfinite(els[j]).all(1)
            C = np.array([[_rank(draws[p][:n][have], els[j][have, i]) for i in range(5)] for p in names]) \
                if names else np.zeros((0, 5))
            im = a.imshow(np.nan_to_num(C), cmap="coolwarm", vmin=-1, vmax=1, aspect="auto")
            a.set_xticks(range(5), SENS_GAINS)
            a.set_yticks(range(len(names)), names, fontsize=7)
            a.set_title(f"{s.label}: where (rank corr. of elasticity with value)", fontsize=9)
            fig.colorbar(im, ax=a, shrink=0.8)
        fig.tight_layout()
        atomic_savefig(fig, out / "sensitivity.png", dpi=100)
        plt.close(fig)



def _rank(x, y) -> float:
    r = rank_correlation(x, y)
    return 0.0 if r is None else r


def bench_figure(r: dict, path) -> None:
    """`eha bench`'s scaling figure: cost per trajectory-step against batch size and against
    simulated time, and XLA's memory against batch size."""
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for dtype, marker in (("float32", "o"), ("float64", "s")):
        rows = [f for f in r["forward"] if f["dtype"] == dtype]
        b = [f["batch"] for f in rows]
        ax[0].loglog(b, [f["ns_per_traj_step"] for f in rows], marker=marker, label=dtype)
        ax[2].loglog(b, [f["xla_mem_mib"] for f in rows], marker=marker, label=dtype)
    target = r["targets"]["ns_per_traj_step"]["target"].split()[-1]
    ax[0].axhline(float(target), color="k", ls="--", lw=0.8, label=f"target {target} ns")
    ax[0].set(xlabel="batch (trajectories per call)", ylabel="ns per trajectory-step",
              title="forward cost against batch")
    d = r["duration"]
    ax[1].semilogx([x["T"] for x in d], [x["ns_per_traj_step"] for x in d], marker="o")
    ax[1].set_ylim(0, 1.2 * max(x["ns_per_traj_step"] for x in d))
    ax[1].set(xlabel="simulated time T [s]", ylabel="ns per trajectory-step",
              title=f"against simulated time (batch {d[0]['batch']})")
    ax[2].set(xlabel="batch (trajectories per call)", ylabel="MiB (XLA buffers)", title="memory against batch")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[2].legend(fontsize=8)
    host = f"; {summary(r['host'])}" if r.get("host") else ""
    fig.suptitle(f"eha bench: {r['devices']} {r['platform']} device(s) ({r.get('device_kind', '?')}{host}), "
                 f"float32 unless marked, 10 kHz ZOH, hard friction, sign law", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)
    plt.close(fig)
