"""``eha reproduce``: analogues of the paper's Figs 3–5 and a metrics table.

For each reference axis (x, y, z: Figs 3, 4, 5) the placed design (eigenvalues −27, −31, −1)
and the table's raw gains (k1 = 1.76e3, k2 = 72.0833) are simulated on the paper's plant
(27) with the disturbance M and, by default, hard Karnopp + Stribeck friction.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import ehajax as eh

from .io import atomic_write_json, atomic_write_text
from .plots import tracking_figure

__all__ = ["reproduce", "DESIGNS"]

DESIGNS = {
    "placed": ("placed design: eigs (-27, -31, -1)", lambda plant: eh.paper_placed_gains(plant)),
    "table": ("table gains: k1 = 1.76e3, k2 = 72.0833", lambda plant: eh.paper_table_gains()),
}
FIGS = {"x": "fig3_x_tracking.png", "y": "fig4_y_tracking.png", "z": "fig5_z_tracking.png"}
COLUMNS = ("design", "axis", "rms_error_mm", "max_error_mm", "itae", "u_rms_mA", "u_tv_A", "max_x3_over_Ps",
           "diverged", "k0", "k1", "k2", "k3", "k4", "eigenvalues")


def _fmt_eigs(ev) -> str:
    return " ".join(f"{v:.4g}" for v in ev)


def reproduce(config: dict, out: Path) -> list[dict]:
    """Run the 2 designs × 3 axes, write figures and ``metrics.{csv,md,json}`` to ``out``."""
    setup = eh.config_from_dict(config)
    sim = setup.sim.recording(100)
    rows = []
    for axis, fig_name in FIGS.items():
        runs = []
        sc = setup.scenario(eh.AXES[axis])
        for name, (label, make) in DESIGNS.items():
            g = make(setup.plant)
            res = eh.simulate(g, sc, sim)
            m = res.metrics.as_dict()
            ev = eh.eigenvalues(g, setup.plant)
            runs.append((f"{label}\nRMS {1e3 * m['rms_error']:.3f} mm", res.trajectory))
            rows.append({
                "design": name, "axis": axis,
                "rms_error_mm": 1e3 * m["rms_error"], "max_error_mm": 1e3 * m["max_error"], "itae": m["itae"],
                "u_rms_mA": 1e3 * m["u_rms"], "u_tv_A": m["u_tv"], "max_x3_over_Ps": m["max_x3_over_Ps"],
                "diverged": m["diverged"], **{k: float(getattr(g, k)) for k in ("k0", "k1", "k2", "k3", "k4")},
                "eigenvalues": _fmt_eigs(ev),
            })
            print(f"{axis}  {name:6s}  rms {rows[-1]['rms_error_mm']:8.3f} mm  max {rows[-1]['max_error_mm']:8.3f} mm"
                  f"  eigs {rows[-1]['eigenvalues']}")
        tracking_figure(out / fig_name, runs,
                        f"{axis} tracking, M = {float(setup.plant.M):g} N, friction {sim.friction}, T = {sim.T:g} s",
                        supply=float(setup.plant.Ps), stroke=float(setup.hydraulics.stroke))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "metrics.csv", buf.getvalue())
    md = ["| design | axis | RMS error [mm] | max error [mm] | u RMS [mA] | u TV [A] | max x3/Ps | eigenvalues of A_s |",
          "|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['design']} | {r['axis']} | {r['rms_error_mm']:.3f} | {r['max_error_mm']:.3f} | {r['u_rms_mA']:.3f} "
           f"| {r['u_tv_A']:.2f} | {r['max_x3_over_Ps']:.3f} | {r['eigenvalues']} |" for r in rows]
    plant = "Plant (27)" if sim.plant == "paper" else "Physical plant (two chambers, cavitation, end stops)"
    settings = (f"{plant}, M = {float(setup.plant.M):g} N, friction {sim.friction}, T = {sim.T:g} s, dt = {sim.dt:g} s, "
                f"controller every {sim.control_every} step(s), chen start {setup.chen_start}, {sim.dtype}. "
                "Regenerate: `eha reproduce`.")
    atomic_write_text(out / "metrics.md", settings + "\n\n" + "\n".join(md) + "\n")
    atomic_write_json(out / "metrics.json", {"settings": settings, "rows": rows})
    return rows
