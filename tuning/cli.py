"""The ``eha`` command line: ``eha simulate``, ``reproduce``, ``bench``, ``tune``, ``sweep``, ``export``, ``config``, ``check-grad``.

Bad input anywhere prints one line ``eha: error: …`` on stderr and exits with status 2,
without a traceback and without writing a partial output file.
"""

from __future__ import annotations

import argparse
import sys

from .host import use_host_cores

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints the usage too)
        raise SystemExit(_fail(message))


def _fail(message: str) -> int:
    print(f"eha: error: {message}", file=sys.stderr)
    return 2


def _floats(n: int | None = None):
    def parse(text: str):
        try:
            vals = [complex(v.replace(" ", "")) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
        if n is not None and len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return [v.real if v.imag == 0 else v for v in vals]

    return parse


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="F", help="TOML config file (flags override it)")
    p.add_argument("--T", type=float, help="simulated time [s] (default 1)")
    p.add_argument("--dt", type=float, help="plant RK4 step [s] (default 1e-5)")
    p.add_argument("--M", type=float, help="constant disturbance force [N] (default 300)")
    p.add_argument("--friction", choices=("on", "off", "hard", "smooth"),
                   help="Karnopp+Stribeck friction: on = hard (default off)")
    p.add_argument("--control-rate", type=float, metavar="HZ",
                   help="digital controller rate with ZOH (default: every plant step)")
    p.add_argument("--u-max", type=float, nargs="?", const=0.01, metavar="A",
                   help="current limit [A]; bare flag = 0.01 (default: no limit)")
    p.add_argument("--precision", choices=("f32", "f64"), help="float precision (default f32)")
    p.add_argument("--plant", choices=("paper", "physical"),
                   help="plant model: paper = (27), physical = two chambers, reverse flow, cavitation, end stops "
                        "(default paper)")


def _copy_given(a, table: dict, names) -> None:
    """Copy the flags the user gave (not None) into a config table, under the same names."""
    table.update({n: getattr(a, n) for n in names if getattr(a, n) is not None})


def _sim_overrides(a, d: dict) -> None:
    _copy_given(a, d.setdefault("plant", {}), ("M",))
    sim = d.setdefault("sim", {})
    _copy_given(a, sim, ("T", "dt", "u_max", "precision", "control_rate", "plant"))
    if a.friction is not None:
        sim["friction"] = {"on": "hard"}.get(a.friction, a.friction)


def _load(a) -> dict:
    from ehajax.config import load_config

    return load_config(a.config) if a.config else {}


def _enable_precision(d: dict) -> None:
    import jax

    if d.get("sim", {}).get("precision") == "f64":
        jax.config.update("jax_enable_x64", True)


def _parser() -> argparse.ArgumentParser:
    top = _Parser(prog="eha", description="Electro-hydraulic actuator: block-control sliding-mode simulator and tuner.")
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate one closed-loop scenario and print its metrics",
                       description="Simulate one scenario: plant (27) under control law (24), Chen reference (28).")
    g = s.add_argument_group("controller")
    g.add_argument("--eigs", type=_floats(3), metavar="L1,L2,L3",
                   help="place k0..k2 at these eigenvalues of A_s (default -27,-31,-1)")
    for k in ("k0", "k1", "k2"):
        g.add_argument(f"--{k}", type=float, help=f"raw gain {k} (instead of --eigs)")
    g.add_argument("--k3", type=float, help="z3 block gain (default 100)")
    g.add_argument("--k4", type=float, help="switching amplitude (default 9.6e7)")
    g.add_argument("--switch", choices=("sign", "tanh", "sat"), help="switching law (default sign)")
    g.add_argument("--phi", type=float, help="boundary-layer width of tanh/sat [m/s^3] (default 1e4)")
    r = s.add_argument_group("reference")
    r.add_argument("--axis", choices=("x", "y", "z"), help="Chen state used as reference (default x)")
    r.add_argument("--chen-start", type=_floats(3), metavar="X,Y,Z", help="Chen state at t=0")
    _add_sim_args(s)
    o = s.add_argument_group("output")
    o.add_argument("--json", metavar="OUT", help="write metrics (and gradients) as JSON")
    o.add_argument("--plot", metavar="OUT.png", help="write a tracking figure")
    o.add_argument("--gains", metavar="gains.json", help="evaluate a gain table row (flags override it)")
    o.add_argument("--row", type=int, default=None, help="row of --gains (default 0)")
    o.add_argument("--grad", action="store_true",
                   help="also report d(mse)/d(k0..k4, phi) through the smoothed (tanh) loop")
    s.set_defaults(run=_simulate)

    rp = sub.add_parser("reproduce", help="the paper's Figs 3-5 and a metrics table in results/paper/",
                        description="Reproduce Figs 3-5: x, y, z tracking for the placed design and the table's gains.")
    rp.add_argument("--out", default="results/paper", help="output folder (default results/paper)")
    _add_sim_args(rp)
    rp.set_defaults(run=_reproduce)

    t = sub.add_parser("tune", help="tune gains on training scenarios; validate with the hard sign on held-out ones",
                       description="Tune k0..k4 (or eigenvalues) over Chen segments x M; writes gains.json/csv, "
                                   "validation tables and figures to --out.")
    t.add_argument("--method", choices=("auto", "adam", "sgd", "lbfgs", "cem", "cma", "hybrid"), default="auto",
                   help="auto (default): hybrid for the sign row, adam for the tanh rows; adam or sgd: gradient "
                        "descent with step acceptance (the sign row on a tanh surrogate); lbfgs (optax L-BFGS, zoom "
                        "line search); cem (population); hybrid = cem then adam; cma is not implemented")
    t.add_argument("--iters", type=int, default=80, help="iterations per row in total (CEM generations + descent "
                                                         "steps; hybrid: half each)")
    t.add_argument("--segments", type=int, default=8, help="training Chen segments (each on x, y, z)")
    t.add_argument("--segment-length", type=float, default=0.5, help="training segment length [s]")
    t.add_argument("--M-range", type=_floats(2), default=[0.0, 600.0], metavar="LO,HI", help="disturbance range [N]")
    t.add_argument("--n-M", type=int, default=3, help="training M values per condition")
    t.add_argument("--schedule", metavar="M=V1,V2,...", help="tune one row per M bucket, e.g. M=0,150,300,450,600")
    t.add_argument("--objective", choices=("mean", "cvar", "mean_cvar", "max"),
                   help="aggregate over scenarios: mean (the default), cvar (the worst --cvar-alpha fraction), "
                        "mean_cvar (their sum; the default with --uncertainty) or max (smooth)")
    t.add_argument("--cvar-alpha", type=float, default=0.1, help="tail fraction of cvar and mean_cvar (default 0.1)")
    t.add_argument("--uncertainty", metavar="SPEC.toml",
                   help="robust tuning: train on plants drawn from this uncertainty spec (a file, or 'uncertainty' for "
                        "the built-in one), fresh at every step; the controller rate, delay and current limit come "
                        "from the spec unless given; adds a validation on held-out drawn plants")
    t.add_argument("--plants", type=int, default=64, help="with --uncertainty: plant draws per step (default 64)")
    t.add_argument("--pressure-weight", type=float,
                   help="weight of the |x3| > 0.9 Ps penalty in the cost (default 100; with --uncertainty 1)")
    t.add_argument("--init", metavar="gains.json#N",
                   help="start every row from this table row (or 'paper') instead of the paper's placed design")
    t.add_argument("--heldout-plants", type=int, default=1000,
                   help="with --uncertainty: drawn plants of the held-out check (default 1000)")
    t.add_argument("--space", choices=("eigs", "raw"), default="eigs", help="parametrisation (default eigs)")
    t.add_argument("--complex-pair", action="store_true", help="eigenvalues as a conjugate pair + a real one")
    t.add_argument("--chattering-budgets", type=_floats(), default=[0.1, 0.5, 2.0, float("inf")], metavar="B1,B2,...",
                   help="one row per budget on the mean sum|du| per second [A/s]: a finite budget tunes the tanh law "
                        "and its phi, inf the sign law (default 0.1,0.5,2,inf)")
    t.add_argument("--continuation", action="store_true",
                   help="run the rows from the loosest budget to the tightest, each after the first starting at the "
                        "row before with --warm-iters (default: every row from the paper design with --iters)")
    t.add_argument("--warm-iters", type=int, default=40,
                   help="iterations of a row started at the row before, with --continuation (default 40)")
    t.add_argument("--branch", type=float, default=3e-3, metavar="M",
                   help="spool width [m] over which the tanh rows blend the +- branch of b4 (0 = the paper's "
                        "sgn(x4), a law discontinuous at x4 = 0; default 3e-3)")
    t.add_argument("--train-friction", choices=("smooth", "hard"), default="smooth",
                   help="friction of the training runs (default smooth; held-out validation is always hard)")
    t.add_argument("--phi0", type=float, default=1e5, help="boundary layer of the start [m/s^3] (default 1e5)")
    t.add_argument("--estimator", choices=("auto", "pathwise", "smoothing"), default="auto",
                   help="gradient of the descent: pathwise (autodiff), smoothing (Gaussian smoothing, 16 antithetic "
                        "pairs) or auto (default: smoothing for the sign law and for a budget with the hard branch, "
                        "else pathwise, with steps into a growing-tangent regime rejected)")
    t.add_argument("--no-surrogate", action="store_true",
                   help="adam/sgd/lbfgs: descend the sign row on the sign law itself (smoothing gradients) instead "
                        "of on the tanh surrogate (its layer tuned, pathwise gradients) validated on the sign law")
    t.add_argument("--population", type=int, default=64, help="CEM population")
    t.add_argument("--lr", type=float, default=0.2, help="adam learning rate (log-space; steps are backtracked)")
    t.add_argument("--grad-mode", choices=("fwd", "rev"), default="fwd",
                   help="fwd = jacfwd (default, measured faster on the training problem), "
                        "rev = reverse mode with checkpointing")
    t.add_argument("--dt", type=float, default=5e-5, help="training plant step [s] (default 5e-5)")
    t.add_argument("--heldout-segments", type=int, default=10, help="held-out Chen segments (each on x, y, z)")
    t.add_argument("--plant", choices=("paper", "physical"), default="paper",
                   help="plant of the held-out validation (training always runs the paper plant (27), the "
                        "controller's design model; default paper)")
    t.add_argument("--delay", type=int, metavar="N",
                   help="computation delay of the controller in samples, in training and validation (default 0; "
                        "with --uncertainty the spec's)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", default="results/tuned", help="output folder (default results/tuned)")
    t.add_argument("--config", metavar="F", help="TOML config for plant/friction/reference parameters")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(run=_tune)

    mt = sub.add_parser("methods", help="compare the search methods on one row of the Pareto table",
                        description="Tune one chattering-budget row with cem, hybrid, adam/sgd (smoothing or "
                                    "pathwise gradients) and L-BFGS from the paper design; writes methods.md/json and "
                                    "each method's tune output under --out.")
    mt.add_argument("--budget", type=float, default=0.5, help="chattering budget [A/s] of the row (inf = sign law)")
    mt.add_argument("--iters", type=int, default=40, help="iterations per method (default 40)")
    mt.add_argument("--lbfgs-iters", type=int, default=10, help="L-BFGS iterations (each runs a zoom line search "
                                                                "of reverse-mode gradients; default 10)")
    mt.add_argument("--only", nargs="+", metavar="NAME", help="a subset of the methods, by output folder (cem, hybrid, "
                                                              "adam, adam_smoothing, adam_pathwise, adam_sign, "
                                                              "sgd_smoothing, lbfgs)")
    mt.add_argument("--out", default="results/methods", help="output folder (default results/methods)")
    mt.set_defaults(run=_methods)

    cf = sub.add_parser("config", help="print a built-in config file (to copy and edit), or list them",
                        description="Without a name: list the built-in configs.  With one: print it, e.g. "
                                    "`eha config uncertainty > my_spec.toml`.")
    cf.add_argument("name", nargs="?", help="paper or uncertainty")
    cf.set_defaults(run=_config)

    e = sub.add_parser("export", help="convert gains.json to csv, toml, a C header, or C99 controller code",
                       description="Convert a gain table; writes to --out or stdout.  --format c writes "
                                   "ehajax_controller.h/.c into the folder --out: the control law (24) of one row "
                                   "with its gains, current limit, sample period, delay and model constants, "
                                   "ready to compile into a controller (README: Deploying gains).")
    e.add_argument("table", help="gains.json")
    e.add_argument("--format", choices=("csv", "toml", "c-header", "c"), required=True)
    e.add_argument("--out", metavar="F", help="output file (default stdout); for --format c a folder (required)")
    e.add_argument("--row", type=int, help="c: the row to export (required when the table has several)")
    e.add_argument("--precision", choices=("double", "float"), default="double",
                   help="c: arithmetic of the law (default double; the API is double either way)")
    e.add_argument("--rate", type=float, metavar="HZ", help="c: controller sample rate (default: the table's)")
    e.add_argument("--delay", type=int, metavar="N", help="c: computation delay [samples] (default: the table's)")
    e.add_argument("--u-max", metavar="A", help="c: current limit [A], or 'none' (default: the table's)")
    e.add_argument("--check", action="store_true",
                   help="c: compile the export with the system C compiler and compare it with the simulator "
                        "(10 000 random inputs, and a 1 s closed loop on a held-out segment)")
    e.set_defaults(run=_export)

    c = sub.add_parser("check-grad", help="autodiff vs central finite differences of the objective, per parameter",
                       description="Gradient check on a short run of the tuning objective (float64).")
    c.add_argument("--gains", metavar="gains.json", help="check at a table row (default: the paper design)")
    c.add_argument("--row", type=int, default=0)
    c.add_argument("--T", type=float, default=0.05, help="segment length [s] (default 0.05)")
    c.add_argument("--eps", type=float, default=1e-6,
                   help="finite-difference step in log-space (default 1e-6: the ZOH loop is rough at larger steps)")
    c.add_argument("--space", choices=("eigs", "raw"), default="eigs")
    c.add_argument("--phi", type=float, help="boundary layer [m/s^3] (default: the row's, else 1e3)")
    c.add_argument("--control-rate", type=float, default=1e4, metavar="HZ", help="controller rate (default 1e4)")
    c.set_defaults(run=_check_grad)

    w = sub.add_parser("sweep", help="Monte-Carlo robustness sweep of gain tables under an uncertainty spec",
                       description="Run gain tables on the same N samples of plant/friction/disturbance/sensor "
                                   "uncertainty x Chen segments, with a digital controller; writes samples.csv, "
                                   "summary.json/md, figures.  Resumes a killed run from its last chunk.",
                       epilog="Several processes: give --coordinator HOST:PORT --num-processes N --process-id I "
                              "(or EHAJAX_COORDINATOR / EHAJAX_NUM_PROCESSES / EHAJAX_PROCESS_ID) to every "
                              "process, or --distributed under Slurm.")
    w.add_argument("--gains", nargs="+", required=True, metavar="TABLE",
                   help="gains.json, gains.json#ROW, paper (placed design) or paper-table; several = compare them")
    w.add_argument("--row", type=int, default=0, help="row of each gains.json without #ROW (default 0)")
    w.add_argument("--samples", type=int, default=1000, help="number of uncertainty samples (default 1000)")
    w.add_argument("--uncertainty", default="uncertainty", metavar="SPEC.toml",
                   help="uncertainty spec file (default: the built-in one, 'uncertainty'; print it with "
                        "eha config uncertainty)")
    w.add_argument("--seed", type=int, default=0, help="seed of the samples, segments and noise (default 0)")
    w.add_argument("--plant", choices=("paper", "physical"),
                   help="plant model of the runs (default: the spec's [digital] plant, else paper)")
    w.add_argument("--out", default="results/sweep", help="output folder (default results/sweep)")
    w.add_argument("--chunk", type=int, help="samples per chunk, the unit of resuming (default: sized to memory, "
                                             "at most 4096)")
    w.add_argument("--device-batch", type=int, metavar="N",
                   help="trajectories per device in one simulator call (default 6144 on a CPU, else what memory "
                        "allows)")
    w.add_argument("--sensitivity-samples", type=int, default=256, metavar="K",
                   help="gain sensitivities for the first K samples (10 extra runs each; 0 = none; default 256)")
    w.add_argument("--sensitivity-step", type=float, default=0.05, metavar="H",
                   help="relative gain step of the central differences (default 0.05)")
    w.add_argument("--fresh", action="store_true", help="discard the chunks of an earlier run in --out")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    d = w.add_argument_group("several processes (jax.distributed)")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    d.add_argument("--num-processes", type=int, help="number of processes")
    d.add_argument("--process-id", type=int, help="this process's id, 0..N-1")
    d.add_argument("--distributed", action="store_true", help="detect the cluster (Slurm, ...) automatically")
    w.set_defaults(run=_sweep)

    b = sub.add_parser("bench", help="measure forward/gradient speed, baselines and step-size accuracy",
                       description="Benchmark the batched loop; writes bench.json and bench.md (see README).")
    b.add_argument("--quick", action="store_true",
                   help="shorter runs of every section (a smoke test of the bench; its figures are noisier)")
    b.add_argument("--json", metavar="OUT", help="also write the figures to this JSON file")
    b.add_argument("--out", default="results/bench", help="folder for bench.json / bench.md (default results/bench)")
    b.set_defaults(run=_bench)
    return top


def _controller_overrides(a, d: dict) -> None:
    c, ref = d.setdefault("controller", {}), d.setdefault("reference", {})
    raw = {k: getattr(a, k) for k in ("k0", "k1", "k2") if getattr(a, k) is not None}
    if a.eigs is not None and raw:
        raise ValueError("give either --eigs or --k0/--k1/--k2, not both")
    if a.eigs is not None:
        for k in ("k0", "k1", "k2"):
            c.pop(k, None)
        c["eigs"] = a.eigs
    if raw:
        c.pop("eigs", None)
        c.update(raw)
    _copy_given(a, c, ("k3", "k4", "phi", "switch"))
    _copy_given(a, ref, ("axis", "chen_start"))


def _table_controller(a, d: dict) -> None:
    """Put row ``--row`` of ``--gains`` into the controller table (before the flag overrides)."""
    if a.gains is None:
        if a.row is not None:
            raise ValueError("--row needs --gains")
        return
    from tuning.table import GAIN_KEYS, load_row

    row = load_row(a.gains, 0 if a.row is None else a.row)
    c = d.setdefault("controller", {})
    c.pop("eigs", None)
    c.update({k: float(row[k]) for k in GAIN_KEYS} | {"switch": row["switch"], "branch": float(row.get("branch", 0.0))})


def _simulate(a) -> int:
    from tuning.io import atomic_write_json, check_writable

    d = _load(a)
    _table_controller(a, d)
    _controller_overrides(a, d)
    _sim_overrides(a, d)
    for path in (a.json, a.plot):
        if path:
            check_writable(path)
    _enable_precision(d)

    import dataclasses

    import jax

    import ehajax as eh
    from tuning.table import eigs_json, gains_json

    setup = eh.config_from_dict(d)
    sim = setup.sim
    if a.plot:
        sim = sim.recording(sim.n_steps // 2000)  # about 2000 samples for the figure
    sc = setup.scenario()
    res = eh.simulate(setup.gains, sc, sim)
    out = res.metrics.as_dict()
    out["gains"] = gains_json(setup.gains)
    out["eigenvalues"] = eigs_json(eh.eigenvalues(setup.gains, setup.plant))
    out["settings"] = {"axis": "xyz"[setup.axis], "chen_start": list(setup.chen_start), "M": float(setup.plant.M),
                       **{k: getattr(sim, k) for k in ("T", "dt", "control_every", "friction", "u_max", "dtype", "plant")}}
    if sim.plant == "physical":
        out["settings"]["hydraulics"] = dataclasses.asdict(setup.hydraulics)
    if a.grad:
        g_smooth = setup.gains.replace(switch="tanh")
        grad = jax.jit(jax.grad(lambda g: eh.rollout(g, sc, dataclasses.replace(sim, record_every=0)).metrics.mse))(g_smooth)
        out["grad_mse"] = {k: float(getattr(grad, k)) for k in ("k0", "k1", "k2", "k3", "k4", "phi")}
        out["grad_switch"] = "tanh"
        one = eh.stack_scenarios([sc])
        out["tangent_growth_per_s"] = float(eh.tangent_growth(g_smooth, one, dataclasses.replace(sim, record_every=0))[0])
    if a.plot:
        from tuning.plots import tracking_figure

        tracking_figure(a.plot, [(f"{setup.gains.switch}, axis {'xyz'[setup.axis]}, {sim.plant} plant", res.trajectory)],
                        f"eha simulate: RMS error {1e3 * out['rms_error']:.3f} mm", supply=float(setup.plant.Ps),
                        stroke=float(setup.hydraulics.stroke))
    if a.json:
        atomic_write_json(a.json, out)
    print(f"rms_error {1e3 * out['rms_error']:.4f} mm  max_error {1e3 * out['max_error']:.4f} mm  "
          f"u_rms {1e3 * out['u_rms']:.3f} mA  max|x1| {1e3 * out['max_abs_x1']:.2f} mm  diverged {out['diverged']}")
    if sim.plant == "physical":
        print(f"chamber pressures {1e-6 * out['min_chamber_pressure']:.4f} .. {1e-6 * out['max_chamber_pressure']:.4f} MPa "
              f"(supply {1e-6 * float(setup.plant.Ps):.2f} MPa)")
    if a.grad:
        print("grad_mse (tanh loop): " + "  ".join(f"{k} {v:.4e}" for k, v in out["grad_mse"].items()))
        verdict = "useful" if out["tangent_growth_per_s"] <= eh.SMOOTH_GROWTH else "NOT useful (relay-like loop)"
        print(f"tangent growth {out['tangent_growth_per_s']:.3g} 1/s: pathwise gradients {verdict} "
              f"(threshold {eh.SMOOTH_GROWTH:g} 1/s)")
    return 0


def _reproduce(a) -> int:
    from pathlib import Path

    d = _load(a)
    d.setdefault("sim", {}).setdefault("T", 2.0)
    d["sim"].setdefault("friction", "hard")
    _sim_overrides(a, d)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    _enable_precision(d)
    from tuning.reproduce import reproduce

    reproduce(d, out)
    return 0


def _tune_settings(a):
    """The :class:`tuning.tune.TuneSettings` of parsed ``eha tune`` flags (with no flags, its defaults)."""
    from tuning.objective import Weights
    from tuning.tune import TuneSettings

    schedule = None
    if a.schedule is not None:
        text = a.schedule.split("=", 1)[1] if a.schedule.startswith("M=") else a.schedule
        try:
            schedule = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"--schedule must look like M=0,150,300, got {a.schedule!r}") from None
    digital = {"delay": 0 if a.delay is None else a.delay}
    if a.uncertainty is not None:
        from tuning.uncertainty import load_spec

        spec = load_spec(a.uncertainty)
        digital = {"control_rate": spec.digital.rate_hz, "u_max": spec.digital.u_max,
                   "delay": spec.digital.delay if a.delay is None else a.delay}
    return TuneSettings(method=a.method, iters=a.iters, segments=a.segments, segment_length=a.segment_length,
                        M_range=tuple(a.M_range), n_M=a.n_M, schedule=schedule, seed=a.seed,
                        objective=a.objective or ("mean_cvar" if a.uncertainty else "mean"), cvar_alpha=a.cvar_alpha,
                        uncertainty=a.uncertainty, plants=a.plants, heldout_plants=a.heldout_plants, init=a.init,
                        **digital,
                        weights=Weights(x3_over=a.pressure_weight if a.pressure_weight is not None
                                        else (1.0 if a.uncertainty else Weights().x3_over)),
                        space=a.space, complex_pair=a.complex_pair,
                        budgets=tuple(float(b.real) if isinstance(b, complex) else float(b)
                                      for b in a.chattering_budgets),
                        phi0=a.phi0, branch=a.branch, train_friction=a.train_friction, warm_iters=a.warm_iters,
                        estimator=a.estimator, surrogate=not a.no_surrogate, continuation=a.continuation,
                        population=a.population, lr=a.lr, grad_mode=a.grad_mode, dt=a.dt,
                        heldout_segments=a.heldout_segments, plant=a.plant)


def _tune(a) -> int:
    from pathlib import Path

    from tuning.tune import tune

    d = _load(a)
    s = _tune_settings(a)
    import ehajax as eh

    setup = eh.config_from_dict(d)
    init = None
    if a.init is not None:
        from tuning.sweep import resolve_gains

        init = resolve_gains([a.init])[0].gains
    r = tune(s, Path(a.out), plant=setup.plant, friction=setup.friction, chen=setup.chen, progress=not a.quiet,
             init=init)
    print(f"wrote {a.out}/gains.json, gains.csv, validation.md, figures ({r['wall_s']:.0f} s)")
    return 0


def _methods(a) -> int:
    from pathlib import Path

    from tuning.compare import CANDIDATES, compare

    names = list(CANDIDATES)
    if a.only:
        folders = {CANDIDATES[n][0]: n for n in names}
        bad = [w for w in a.only if w not in folders]
        if bad:
            raise ValueError(f"--only: unknown method(s) {bad}; choose from {', '.join(folders)}")
        names = [folders[w] for w in a.only]
    if a.iters < 1 or a.lbfgs_iters < 1:
        raise ValueError("--iters and --lbfgs-iters must be >= 1")
    iters = {n: a.lbfgs_iters if n.startswith("lbfgs") else a.iters for n in names}
    rows = compare(a.budget, iters, Path(a.out), names=names)
    for r in rows:
        print(f"{r['method']}: held-out {r['heldout_rms_mm']:.4f} mm at {r['heldout_u_tv_per_s']:.3f} A/s, "
              f"{r['wall_s']:.0f} s, {r['traj_s']:.0f} trajectory-s")
    print(f"wrote {a.out}/methods.md")
    return 0


def _config(a) -> int:
    from ehajax.config import builtin_configs, find_config

    if a.name is None:
        for name, path in builtin_configs().items():
            print(f"{name}\t{path}")
        return 0
    if a.name not in builtin_configs():
        raise ValueError(f"no built-in config {a.name!r} (built in: {', '.join(builtin_configs())})")
    sys.stdout.write(find_config(a.name).read_text())
    return 0


def _export(a) -> int:
    from tuning.table import export, load

    table = load(a.table)
    if a.format == "c":
        return _export_c(a, table)
    given = [f"--{k.replace('_', '-')}" for k in ("row", "rate", "delay", "u_max") if getattr(a, k) is not None]
    if given or a.check or a.precision != "double":
        raise ValueError(f"{' '.join(given + ['--check'] * a.check) or '--precision'} only applies to --format c")
    text = export(table, a.format)
    if a.out:
        from tuning.io import atomic_write_text, check_writable

        atomic_write_text(check_writable(a.out), text)
    else:
        sys.stdout.write(text)
    return 0


def _export_c(a, table) -> int:
    from tuning.ccode import spec_from_table, write

    if not a.out:
        raise ValueError("--format c writes two files: give the folder with --out DIR")
    from pathlib import Path

    u_max = "table"
    if a.u_max is not None:
        try:
            u_max = None if a.u_max.lower() == "none" else float(a.u_max)
        except ValueError:
            raise ValueError(f"--u-max must be a current [A] or 'none', got {a.u_max!r}") from None
    spec = spec_from_table(table, a.row, rate_hz=a.rate, delay=a.delay, u_max=u_max, precision=a.precision,
                           name=a.table)
    for path in write(spec, Path(a.out)):
        print(f"wrote {path}")
    limit = "no current limit" if spec.u_max is None else f"|u| <= {spec.u_max:g} A"
    print(f"{spec.gains.switch} law, {spec.rate_hz:g} Hz, delay {spec.delay} sample(s), {limit}, {spec.precision}")
    if not a.check:
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)
    from tuning.ccheck import compiler, heldout_scenario, verify

    if compiler() is None:
        raise ValueError("--check needs a C compiler: none found (set CC, or install cc/gcc/clang)")
    scenario = heldout_scenario(table, a.row, spec)
    print(f"checking with {compiler()} on held-out segment 0 (x axis, M = {float(scenario.plant.M):g} N, hard friction)")
    return 0 if verify(spec, scenario) else 1


def _check_grad(a) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import ehajax as eh
    from tuning.gradcheck import gradient_check

    if a.gains:
        from tuning.table import gains_from_row, load_row

        g0 = gains_from_row(load_row(a.gains, a.row))
    else:
        g0 = eh.paper_placed_gains(phi=1e3)
    if a.phi is not None:
        g0 = g0.replace(phi=a.phi)
    c = gradient_check(g0, a.space, a.T, a.control_rate, a.eps)
    print(f"objective {c.value:.6e} at {c.space.describe(c.theta)}  (T = {a.T} s, phi = {float(g0.phi):g}, "
          f"{a.control_rate:g} Hz, +-10 mA, tanh, branch {g0.branch:g} m, float64)")
    print(f"{'parameter':>10} {'autodiff':>14} {'central FD':>14} {'rel. error':>10}")
    for name, ad, fd, rel in zip(c.names, c.autodiff, c.central, c.rel_error):
        print(f"{'log ' + name:>10} {ad:14.6e} {fd:14.6e} {rel:10.2e}")
    print(f"worst relative error {c.worst:.2e}")
    return 0


def _sweep_settings(a):
    """The :class:`tuning.sweep.SweepSettings` of parsed ``eha sweep`` flags (with no flags, its defaults)."""
    from tuning.sweep import SweepSettings

    return SweepSettings(samples=a.samples, seed=a.seed, chunk=a.chunk, sensitivity_samples=a.sensitivity_samples,
                         sensitivity_step=a.sensitivity_step, device_batch=a.device_batch)


def _sweep(a) -> int:
    from pathlib import Path

    from tuning import distributed

    distributed.initialize(a.coordinator, a.num_processes, a.process_id, auto=a.distributed)
    from tuning.plots import sweep_figures
    from tuning.sweep import resolve_gains, run_sweep
    from tuning.uncertainty import load_spec

    # --plant goes into the spec itself, so the manifest and summary record it
    spec = load_spec(a.uncertainty, **({"digital": {"plant": a.plant}} if a.plant is not None else {}))
    sources = resolve_gains(a.gains, a.row)
    settings = _sweep_settings(a)
    out = Path(a.out)
    if distributed.is_main():
        out.mkdir(parents=True, exist_ok=True)
    summary = run_sweep(spec, sources, settings, out, fresh=a.fresh, progress=not a.quiet,
                        log=lambda m: print(m, flush=True), figures=sweep_figures)
    if summary is not None:
        for label, t in summary["tables"].items():
            r = t["rms_mm"]
            stats = "all diverged" if r is None else (f"mean {r['mean']:.4g}  p95 {r['p95']:.4g}  "
                                                      f"worst {r['worst']:.4g} mm")
            print(f"{label}: RMS {stats}  failure rate {100 * t['failure_rate']:.1f} %  "
                  f"diverged {t['n_diverged']}/{t['n']}")
        print(f"wrote {out}/summary.json, summary.md, samples.csv, figures")
    return 0


def _bench(a) -> int:
    from pathlib import Path

    from tuning.io import atomic_write_json, atomic_write_text, check_writable

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.json:
        check_writable(a.json)
    from tuning.bench import markdown, run_bench

    import time

    t0 = time.perf_counter()
    r = run_bench(quick=a.quick, progress=lambda msg: print(f"[{time.perf_counter() - t0:4.0f} s] {msg}", flush=True))
    name = "bench_quick" if a.quick else "bench"
    atomic_write_json(out / f"{name}.json", r)
    atomic_write_text(out / f"{name}.md", markdown(r))
    from tuning.plots import bench_figure

    bench_figure(r, out / ("scaling_quick.png" if a.quick else "scaling.png"))
    if a.json:
        atomic_write_json(a.json, r)
    print(f"ns/traj-step {r['ns_per_traj_step']:.2f}  vs_scipy {r['vs_scipy']:.0f}x  vs_numpy {r['vs_numpy']:.0f}x  "
          f"grad/forward {r['grad_over_forward']:.2f} ({r['grad_mode']})  grad mem {r['grad_peak_mem_gib']:.3f} GiB  "
          f"wall {r['wall_s']:.0f} s -> {out / name}.json")
    return 0


def main(argv=None) -> int:
    use_host_cores()
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 0 for --help, 2 (via _Parser.error) for bad input
        return int(e.code or 0)
    try:
        return args.run(args)
    except ValueError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"{e.strerror or e}: {e.filename}" if e.filename else str(e))


if __name__ == "__main__":
    sys.exit(main())
