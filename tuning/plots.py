"""Figures (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import atomic_savefig  # noqa: E402

__all__ = ["tracking_figure"]


def tracking_figure(path, runs, title: str) -> None:
    """Reference and position, error, control current; one column per run.

    Args:
        runs: list of ``(label, Trajectory)``.
    """
    fig, axes = plt.subplots(3, len(runs), figsize=(6 * len(runs), 8), sharex=True, squeeze=False)
    for j, (label, tr) in enumerate(runs):
        t = np.asarray(tr.t)
        r, x1 = np.asarray(tr.ref[:, 0]), np.asarray(tr.x[:, 0])
        ax = axes[:, j]
        ax[0].plot(t, 1e3 * r, "k--", lw=1.2, label="reference r")
        ax[0].plot(t, 1e3 * x1, lw=1.0, label="position x1")
        ax[0].set_ylabel("position [mm]")
        ax[0].legend(loc="upper right", fontsize=8)
        ax[0].set_title(label, fontsize=10)
        ax[1].plot(t, 1e3 * (x1 - r), lw=1.0, color="tab:red")
        ax[1].set_ylabel("error x1 − r [mm]")
        ax[2].plot(t, 1e3 * np.asarray(tr.u), lw=0.3, color="tab:green")
        ax[2].set_ylabel("current u [mA]")
        ax[2].set_xlabel("time [s]")
        for a in ax:
            a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
