"""The ``eha`` command line: ``eha simulate``, ``reproduce``, ``bench``, ``tune``, ``methods``, ``sweep``, ``export``,
``config``, ``check-grad`` (their arguments: :mod:`tuning.cli_args`).

Bad input anywhere prints one line ``eha: error: …`` on stderr and exits with status 2,
without a traceback and without writing a partial output file.
"""

from __future__ import annotations

import sys

from .cli_args import fail as _fail, parser as _parser
from .host import use_host_cores

__all__ = ["main"]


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
    from tuning.bench import run_bench
    from tuning.bench_report import markdown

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


HANDLERS = {
    "simulate": _simulate,
    "reproduce": _reproduce,
    "tune": _tune,
    "methods": _methods,
    "config": _config,
    "export": _export,
    "check-grad": _check_grad,
    "sweep": _sweep,
    "bench": _bench,
}


def main(argv=None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 0 for --help, 2 (via cli_args' error) for bad input
        return int(e.code or 0)
    # XLA reads its flags when JAX starts its backend, after the arguments (parsing starts nothing)
    use_host_cores(multi_output_fusion=getattr(args, "multi_output_fusion", None))
    try:
        return HANDLERS[args.command](args)
    except ValueError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"{e.strerror or e}: {e.filename}" if e.filename else str(e))


if __name__ == "__main__":
    sys.exit(main())
