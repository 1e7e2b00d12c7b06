"""tuning/: search spaces, objective gradient, optimisers, held-out disjointness (float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehajax as eh
from tuning.objective import Objective, Weights, aggregate_costs, barrier, evaluate, scenario_set
from tuning.optimize import Smoothing, cem, descend
from tuning.space import Space
from tuning.tune import TuneSettings, conditions, _row_method, heldout_M

CFG = eh.SimConfig(T=0.02, dt=1e-5, control_every=10, friction="smooth", u_max=0.01, dtype="float64")


def _obj(cfg=CFG, space=Space("eigs"), n=1):
    sc, _ = scenario_set(n, 0, "train", [300.0], dtype=jnp.float64)
    return Objective(space, sc, cfg)


@pytest.mark.parametrize("space", [Space("eigs"), Space("eigs", complex_pair=True), Space("raw")])
def test_space_round_trip(space):
    eigs = np.array([-30 + 10j, -30 - 10j, -5.0]) if space.complex_pair else np.array([-40.0, -20.0, -5.0])
    g = eh.place(eigs, eh.PlantParams(), k3=200.0, k4=5e7)
    th = space.theta(g)
    g2 = space.gains(th, 1e3)
    for k in ("k0", "k1", "k2", "k3", "k4"):
        assert float(getattr(g2, k)) == pytest.approx(float(getattr(g, k)), rel=1e-6)


def test_eigs_space_is_hurwitz_everywhere():
    space = Space("eigs", complex_pair=True)
    rng = np.random.default_rng(0)
    for th in rng.uniform(space.lower, space.upper, size=(20, 5)):
        assert eh.is_hurwitz(space.gains(th, 1e3), eh.PlantParams())


@pytest.mark.parametrize("mode", ["rev", "fwd"])
def test_objective_gradient_matches_finite_differences(mode):
    obj = _obj(dataclasses.replace(CFG, checkpoint=mode == "rev"))
    th = Space("eigs").theta(eh.place(np.array([-40.0, -30.0, -10.0]), eh.PlantParams(), k3=200.0, k4=5e7))
    phi = 1e4
    f = jax.jit(lambda t: obj(t, phi))
    g = jax.jit(jax.grad(f) if mode == "rev" else jax.jacfwd(f))(th)
    for i in range(th.size):
        e = np.zeros_like(th)
        e[i] = 1e-6
        fd = (float(f(th + e)) - float(f(th - e))) / 2e-6
        assert float(g[i]) == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(f(th))))


def test_check_grad_compares_the_tuners_gradient_with_central_differences():
    """`eha check-grad`'s check (tuning.gradcheck): the tanh law with its branch, log k4/φ a
    parameter, the controller at 10 kHz; jacfwd within 1e-4 of the central differences."""
    from tuning.gradcheck import gradient_check

    c = gradient_check(eh.paper_placed_gains(phi=1e3), T=0.02)
    assert c.names == tuple(Space("eigs", tune_phi=True).names) and c.autodiff.shape == (6,)
    assert np.all(np.abs(c.autodiff) > 0) and c.worst < 1e-4, c.rel_error
    g = eh.paper_placed_gains(phi=1e3)
    np.testing.assert_array_equal(c.theta, Space("eigs", tune_phi=True).theta(g))
    with pytest.raises(ValueError, match="must be > 0"):
        gradient_check(eh.paper_placed_gains(phi=1e3), eps=0.0)


def test_value_and_grad_fwd_is_jaxs_value_and_grad():
    from tuning.optimize import value_and_grad

    obj = _obj()
    th = Space("eigs").theta(eh.paper_placed_gains())
    v, g = value_and_grad(obj, th, 1e3, obj.scenarios, "fwd")  # traced objective: no check on its budget
    v1, g1 = jax.jit(jax.value_and_grad(lambda t: obj(t, 1e3)))(th)
    assert float(v) == pytest.approx(float(v1), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g1), rtol=1e-9)


def test_penalties_enter_the_cost():
    obj = _obj()
    th = Space("eigs").theta(eh.paper_placed_gains())
    base = float(obj(th, 1e3))
    heavy = dataclasses.replace(obj, weights=Weights(tv=10.0))
    assert float(heavy(th, 1e3)) > base


def test_aggregates_order():
    J = jnp.asarray(np.random.default_rng(1).lognormal(size=50))
    mean, cvar, smax = (float(aggregate_costs(J, k)) for k in ("mean", "cvar", "max"))
    assert mean < cvar <= float(J.max()) + 1e-12
    assert mean <= smax <= float(J.max()) + 1e-12
    with pytest.raises(ValueError):
        aggregate_costs(J, "median")


def test_population_call_matches_single():
    obj = _obj()
    space = obj.space
    pop = np.stack([space.theta(eh.paper_placed_gains()), space.theta(eh.place(np.array([-50., -60, -70]), eh.PlantParams()))])
    both = np.asarray(obj(jnp.asarray(pop), 1e3))
    assert both == pytest.approx([float(obj(pop[0], 1e3)), float(obj(pop[1], 1e3))], rel=1e-10)


# a population of 3 θ on a batch of 4 scenarios sharded over 2 devices
SHARDED_POPULATION = r"""
import json, re, jax, jax.numpy as jnp, numpy as np, ehajax as eh
from tuning.objective import Objective, evaluate, spread
from tuning.space import Space
sc = spread(eh.Scenario(chen0=jnp.asarray(eh.sample_segments(8, seed=2), jnp.float32), axis=jnp.asarray(np.arange(8) % 3),
                        plant=eh.PlantParams(M=jnp.linspace(0.0, 600.0, 8))))
space = Space("eigs")
obj = Objective(space, sc, eh.SimConfig(T=0.002, dt=5e-5, control_every=2, friction="smooth", u_max=0.01))
pop = jnp.asarray(np.stack([space.theta(eh.paper_placed_gains()), space.theta(eh.place(np.array([-50., -60, -70]), eh.PlantParams())),
                            space.theta(eh.place(np.array([-80., -90, -100]), eh.PlantParams())),
                            space.theta(eh.place(np.array([-40., -45, -50]), eh.PlantParams()))]), jnp.float32)
hlo = evaluate.lower(obj, pop, 1e3, sc).compile().as_text()
print(json.dumps({"vectors": sorted({int(n) for n in re.findall(r"f32\[(\d+)\]", hlo)}),
                  "all_gather": "all-gather(" in hlo,
                  "pop": np.asarray(evaluate(obj, pop, 1e3, sc)).tolist(),
                  "single": [float(evaluate(obj, t, 1e3, sc)) for t in pop]}))
"""


def test_a_population_on_a_sharded_batch_runs_sharded(on_host_devices):
    """P θ on a batch sharded over 2 devices: each device runs its own scenarios for every θ
    (vectors of P·B/2 = 16), with no all-gather; the values are each θ's own.  Laid out θ-major,
    the batch could not be split like its input: XLA gathered it and each device ran all 32.
    (4 θ × 8 scenarios: 16 a device is a multiple of the lanes simulate_batch pads to, so
    nothing is padded; a batch that is not is padded and resharded once, before the loop.)"""
    out = on_host_devices(2, SHARDED_POPULATION)
    assert max(out["vectors"]) == 16 and not out["all_gather"]
    assert out["pop"] == pytest.approx(out["single"], rel=1e-5)


@pytest.mark.parametrize("estimator", ["pathwise", "smoothing"])
def test_tiny_descent_lowers_the_objective(estimator):
    obj = _obj()
    th0 = obj.space.theta(eh.paper_placed_gains())
    th, hist = descend(obj, th0, 6, lr=0.1, estimator=estimator, phi=1e3, smoothing=Smoothing(pairs=4),
                       progress=False)
    assert float(obj(th, 1e3)) < float(obj(th0, 1e3))
    steps = [h for h in hist if "objective" in h]
    assert steps and all(h["estimator"] == estimator and "grad_norm" in h for h in steps)


def test_step_acceptance_never_accepts_a_worse_step():
    obj = _obj()
    th0 = obj.space.theta(eh.paper_placed_gains())
    # lr 3 in log space overshoots: without the acceptance the objective would climb
    th, hist = descend(obj, th0, 10, lr=3.0, estimator="smoothing", phi=1e3, smoothing=Smoothing(pairs=4),
                       progress=False)
    vals = [h["objective"] for h in hist if "objective" in h]
    assert all(b <= a for a, b in zip(vals, vals[1:]))
    assert all(h["trial_objective"] <= h["objective"] for h in hist if h["accepted"])
    assert float(obj(th, 1e3)) <= vals[0]


def test_budget_barrier_is_infinite_above_the_budget():
    obj = _obj(space=Space("eigs", tune_phi=True))
    th = obj.space.theta(eh.paper_placed_gains(phi=1e5))
    J, m = obj.per_scenario(th)
    rate = float(np.mean(m.u_tv) / CFG.T)
    free = float(obj(th))
    inside = dataclasses.replace(obj, budget=2.0 * rate)
    assert float(inside(th)) == pytest.approx(free * (1 - 0.05 * np.log(0.5)), rel=1e-9)
    assert np.isinf(float(dataclasses.replace(obj, budget=0.5 * rate)(th)))


def test_rows_that_differ_only_in_budget_share_one_compiled_program():
    """The budget is a leaf of the Objective pytree: evaluate compiles once for both budgets and
    gives each its own barrier, the value of a direct call (where the budget is a constant)."""
    obj = _obj(space=Space("eigs", tune_phi=True))
    th = jnp.asarray(obj.space.theta(eh.paper_placed_gains(phi=1e5)))
    _, m = obj.per_scenario(th)
    rate = float(np.mean(m.u_tv) / CFG.T)
    assert [type(v) for v in jax.tree_util.tree_leaves(obj)] == [type(v) for v in jax.tree_util.tree_leaves(
        obj.scenarios)] + [float]
    a, b = (dataclasses.replace(obj, budget=f * rate) for f in (1.5, 3.0))
    before = evaluate._cache_size()
    va, vb = (float(evaluate(o, th, None, o.scenarios)) for o in (a, b))
    assert evaluate._cache_size() == before + 1
    assert va == pytest.approx(float(a(th)), rel=1e-12) and vb == pytest.approx(float(b(th)), rel=1e-12)
    assert va > vb  # the tighter budget's barrier is the larger


def test_traced_budget_barrier_is_the_constant_one():
    """Bit for bit in float32, so a table tuned with the budget traced is the one tuned with it
    as a constant; inf gives exactly 1, also where the rate is not finite."""
    rate = jnp.asarray(np.random.default_rng(0).uniform(0.0, 0.3, 4096), jnp.float32)

    def constant(r, b):  # the barrier as written before, with b a constant of the program
        return jnp.where(r / b < 1.0, 1.0 - 0.05 * jnp.log1p(-jnp.minimum(r / b, 1.0 - 1e-6)), jnp.inf)

    for b in (0.1, 0.3, 0.5, 2.0, float("inf")):
        traced = jax.jit(jax.vmap(barrier, (0, None, None)), static_argnums=2)(rate, jnp.float32(b), 0.05)
        const = jax.jit(jax.vmap(lambda r: constant(r, b)))(rate) if np.isfinite(b) else np.ones(4096, np.float32)
        assert np.array_equal(np.asarray(traced), np.asarray(const))
        assert np.array_equal(np.asarray(traced), np.asarray(jax.jit(jax.vmap(lambda r: barrier(r, b, 0.05)))(rate)))
    assert float(barrier(jnp.float32(np.inf), float("inf"), 0.05)) == 1.0
    assert float(barrier(jnp.float32(np.nan), float("inf"), 0.05)) == 1.0
    assert np.isinf(float(barrier(jnp.float32(0.2), 0.1, 0.05)))


def test_objective_from_metrics_is_the_objective_of_that_run():
    obj = _obj(space=Space("eigs", tune_phi=True), n=2)
    th = obj.space.theta(eh.paper_placed_gains(phi=1e5))
    _, m = obj.per_scenario(th)
    rate = float(np.mean(m.u_tv) / CFG.T)
    for budget in (float("inf"), 1.5 * rate):
        o = dataclasses.replace(obj, budget=budget)
        assert float(o.from_metrics(m)) == pytest.approx(float(o(th)), rel=1e-12)


def test_cem_is_deterministic_for_a_seed_and_improves():
    obj = _obj()
    th0 = obj.space.theta(eh.paper_placed_gains())
    a, ha = cem(obj, th0, 1e3, 3, population=8, seed=3, progress=False)
    b, _ = cem(obj, th0, 1e3, 3, population=8, seed=3, progress=False)
    c, _ = cem(obj, th0, 1e3, 3, population=8, seed=4, progress=False)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert ha[-1]["objective"] <= float(obj(th0, 1e3)) + 1e-9  # the start is in every population


def test_auto_method_is_the_hybrid_on_the_sign_row_and_adam_on_tanh_rows():
    assert TuneSettings().method == "auto"
    assert _row_method("auto", "sign") == "hybrid" and _row_method("auto", "tanh") == "adam"
    assert _row_method("adam", "sign") == "adam" and _row_method("cem", "tanh") == "cem"


def test_heldout_is_disjoint_from_training():
    tr, tri = scenario_set(5, 0, "train", [0.0, 300.0, 600.0])
    ho, hoi = scenario_set(5, 0, "heldout", heldout_M(0.0, 600.0, 4, 0, tri["M_values"]))
    va, _ = scenario_set(5, 0, "val", [0.0])
    starts = lambda s: {tuple(np.round(np.asarray(v, np.float64), 9)) for v in np.asarray(s.chen0)}  # noqa: E731
    assert not starts(tr) & starts(ho) and not starts(tr) & starts(va) and not starts(ho) & starts(va)
    assert not set(np.round(hoi["M"], 9)) & set(np.round(tri["M"], 9))
    assert tr.chen0.shape[0] == 5 * 3 * 3 and set(tri["axis"]) == {0, 1, 2}


def test_schedule_conditions_cover_buckets():
    conds = conditions(TuneSettings(schedule=(0.0, 150.0, 300.0)))
    assert [c["M"] for c in conds] == [[0.0, 75.0], [75.0, 225.0], [225.0, 300.0]]
    for c in conds:
        assert all(c["M"][0] <= m <= c["M"][1] for m in c["train_M"])


@pytest.mark.parametrize("kw", [dict(method="bogus"), dict(method="cma"), dict(iters=0), dict(M_range=(5.0, 1.0)),
                                dict(budgets=(0.0,)), dict(budgets=()), dict(estimator="x"), dict(segment_length=-1.0),
                                dict(train_friction="off"), dict(branch=-1.0)])
def test_settings_reject_bad_values(kw):
    with pytest.raises(ValueError):
        TuneSettings(**kw)


# ---- the CLI: tune → gains.json → export / simulate --gains; bad options exit 2 ----

import csv  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tomllib  # noqa: E402

from tuning.cli import main  # noqa: E402
from tuning.table import SCHEMA, dumps_json, gains_from_row, load, row_from_gains  # noqa: E402


@pytest.fixture(scope="module")
def tiny_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    rc = main(["tune", "--method", "hybrid", "--iters", "4", "--segments", "1", "--segment-length", "0.02",
               "--population", "4", "--heldout-segments", "1", "--schedule", "M=0,600",
               "--chattering-budgets", "0.5,inf", "--continuation", "--warm-iters", "2", "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def test_tune_writes_table_validation_and_figures(tiny_table):
    d = load(tiny_table / "gains.json")
    assert d["schema"] == SCHEMA and len(d["rows"]) == 4  # 2 M buckets x 2 budgets
    for k in ("plant", "friction", "train", "heldout", "u_max", "version", "git_commit", "date", "chattering_budgets"):
        assert k in d["provenance"]
    for r in d["rows"]:
        assert set(r["metrics"]) == {"train", "heldout"} and len(r["eigenvalues"]) == 3
        budget = r["condition"]["chattering_budget"]
        assert r["switch"] == ("sign" if budget is None else "tanh")
        if budget is not None:  # the budget holds on the training set
            assert r["metrics"]["train"]["u_tv_per_s_mean"] <= budget * (1 + 1e-5)
    val = json.loads((tiny_table / "validation.json").read_text())
    for v, r in zip(val, d["rows"][::2]):
        assert not set(v["heldout_M"]) & set(r["condition"]["train_M"])
        assert sum(k.startswith("tuned") for k in v["results"]) == 2
    logs = [json.loads(line) for line in (tiny_table / "tune_log.jsonl").read_text().splitlines()]
    assert {row["method"] for row in logs} == {"cem", "adam"}
    # the hybrid descends the sign row on the sign law itself (no surrogate: θ without log(k4/φ))
    assert {len(h["theta"]) for h in logs if h["budget"] == "b=inf" and "theta" in h} == {5}
    assert all(len(r["theta"]) == (5 if r["switch"] == "sign" else 6) for r in d["rows"])
    assert all(r["branch"] == (0.0 if r["switch"] == "sign" else 3e-3) for r in d["rows"])
    for f in ("objective.png", "pareto.png", "before_after.png", "validation.md", "gains.csv"):
        assert (tiny_table / f).stat().st_size > 100


def _paper_rms(table) -> float:
    """The paper design's held-out mean RMS in a tune output folder."""
    return json.loads((table / "validation.json").read_text())[0]["results"]["paper placed (sign)"]["rms_mean"]


def _cem_sign_row(out, *extra) -> tuple:
    """A tiny CEM tune of the sign row alone (two M buckets) into ``out`` with ``extra`` flags:
    (its provenance, the paper design's held-out mean RMS)."""
    rc = main(["tune", "--method", "cem", "--iters", "2", "--segments", "1", "--segment-length", "0.02",
               "--population", "4", "--heldout-segments", "1", "--schedule", "M=0,600",
               "--chattering-budgets", "inf", "--out", str(out), "--quiet", *extra])
    assert rc == 0
    return load(out / "gains.json")["provenance"], _paper_rms(out)


def test_tune_with_a_computation_delay_trains_and_validates_with_it(tiny_table, tmp_path):
    prov, paper = _cem_sign_row(tmp_path, "--delay", "1")
    assert prov["train"]["delay_samples"] == 1 and prov["heldout"]["delay_samples"] == 1
    assert "a computation delay of 1 controller sample" in (tmp_path / "validation.md").read_text()
    assert paper != _paper_rms(tiny_table)  # the same held-out cases, run with the delay


def test_tune_validates_on_the_physical_plant_when_asked(tiny_table, tmp_path):
    prov, paper = _cem_sign_row(tmp_path, "--plant", "physical")
    assert prov["heldout"]["plant"] == "physical" and prov["train"]["plant"] == "paper"
    assert "On the physical plant" in (tmp_path / "validation.md").read_text()
    assert paper != _paper_rms(tiny_table)  # the same held-out cases, another plant


def test_gains_json_round_trips(tiny_table):
    text = (tiny_table / "gains.json").read_text()
    d = load(tiny_table / "gains.json")
    assert dumps_json(d["provenance"], d["rows"]) == text  # rewriting the loaded table changes nothing
    for r in d["rows"]:
        rebuilt = row_from_gains(gains_from_row(r), r["condition"], r["metrics"], theta=r["theta"], space=r["space"])
        assert rebuilt == r  # gains → row → gains loses no digit, eigenvalues recomputed equal


def test_every_export_format_parses(tiny_table, tmp_path):
    d = load(tiny_table / "gains.json")
    paths = {}
    for fmt, name in (("csv", "g.csv"), ("toml", "g.toml"), ("c-header", "g.h")):
        paths[fmt] = tmp_path / name
        assert main(["export", str(tiny_table / "gains.json"), "--format", fmt, "--out", str(paths[fmt])]) == 0
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [float(r["k4"]) for r in rows] == [r["k4"] for r in d["rows"]]
    t = tomllib.loads(paths["toml"].read_text())
    assert t["schema"] == SCHEMA and [r["k0"] for r in t["rows"]] == [r["k0"] for r in d["rows"]]
    gcc = shutil.which("gcc") or shutil.which("cc")
    assert gcc, "a C compiler is needed to check the header"
    src = tmp_path / "use.c"
    src.write_text('#include "g.h"\nint main(void) { return (int)eha_gains[0].k0 > 0 ? 0 : 1; }\n')
    subprocess.run([gcc, "-fsyntax-only", "-Wall", "-Werror", "-I", str(tmp_path), str(src)], check=True)


def test_simulate_evaluates_a_table_row(tiny_table, tmp_path):
    out = tmp_path / "m.json"
    assert main(["simulate", "--gains", str(tiny_table / "gains.json"), "--row", "1", "--T", "0.02",
                 "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["gains"]["k4"] == load(tiny_table / "gains.json")["rows"][1]["k4"]


@pytest.mark.parametrize("args", [
    ["tune", "--iters", "0"], ["tune", "--M-range", "5,1"], ["tune", "--method", "cma"], ["tune", "--method", "x"],
    ["tune", "--schedule", "M=a,b"], ["tune", "--chattering-budgets", "0"], ["export", "missing.json", "--format", "csv"],
    ["export", "pyproject.toml", "--format", "csv"], ["simulate", "--row", "1"],
    ["simulate", "--gains", "missing.json"], ["check-grad", "--gains", "missing.json"],
])
def test_bad_options_exit_2(args, capsys, tmp_path):
    assert main(args + (["--out", str(tmp_path / "o")] if args[0] == "tune" else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("eha: error:")


def test_out_of_range_row_exits_2(tiny_table, capsys):
    assert main(["simulate", "--gains", str(tiny_table / "gains.json"), "--row", "5"]) == 2
    assert "out of range" in capsys.readouterr().err


def test_a_bad_value_in_a_gain_table_names_the_file_row_and_key(tiny_table, tmp_path, capsys):
    d = json.loads((tiny_table / "gains.json").read_text())
    d["rows"][1]["k0"] = "x"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    assert main(["simulate", "--gains", str(bad), "--row", "0"]) == 2
    err = capsys.readouterr().err
    assert "bad.json: row 1: k0 must be a number, got 'x'" in err and len(err.strip().splitlines()) == 1


class _Bowl:
    """A quadratic stand-in objective: adam's bookkeeping without a simulation."""

    space = Space("eigs")
    centre = jnp.log(jnp.array([50.0, 60.0, 70.0, 200.0, 1e8]))
    scenarios = None
    switch = "tanh"
    budget = float("inf")
    n, config = 1, CFG  # for the descent's trajectory-seconds count

    def __call__(self, theta, phi):
        return jnp.sum((theta - self.centre) ** 2, -1)  # a population (P, 5) gives (P,)

    def of_scenarios(self, theta, phi, scenarios):
        return self(theta, phi)


# the descent passes its objective to jitted functions as an argument: a stand-in with no array
# data is a static pytree (hashed by identity, so each instance compiles its own programs)
jax.tree_util.register_static(_Bowl)


def test_adam_early_stop_keeps_the_best_validated_theta():
    th0 = np.log([30.0, 31.0, 1.0, 100.0, 9.6e7])
    seen = []

    def worse_after_first(theta):
        seen.append(np.asarray(theta))
        return float(len(seen))  # the first check is the best; every later one is worse

    th, hist = descend(_Bowl(), th0, 50, lr=0.1, estimator="pathwise", validate=worse_after_first, val_every=1,
                       patience=3, progress=False)
    assert hist[-2]["stopped"].startswith("early stop") and hist[-1]["final"]
    assert len(seen) == 5  # the best, then `patience` checks without improvement, then the final θ
    assert np.allclose(th, seen[0])


def test_adam_runs_on_while_validation_improves():
    th0 = np.log([30.0, 31.0, 1.0, 100.0, 9.6e7])
    vals = iter(np.linspace(10.0, 1.0, 21))  # 20 checks and the final one
    th, hist = descend(_Bowl(), th0, 20, lr=0.1, estimator="pathwise", validate=lambda t: float(next(vals)),
                       val_every=1, progress=False)
    assert not any("stopped" in h for h in hist) and len(hist) == 21 and hist[-1]["validation_end"] == 1.0
    assert float(_Bowl()(jnp.asarray(th), 1e3)) < float(_Bowl()(jnp.asarray(th0), 1e3))


def test_the_descent_step_compiles_once():
    """The optimiser state keeps its types from the first step on, and the jitted step is shared
    by descents with one setting: a second descent on the same objective compiles nothing."""
    from tuning.optimize import _stepper

    bowl, th0 = _Bowl(), np.log([30.0, 31.0, 1.0, 100.0, 9.6e7])
    for _ in range(2):
        descend(bowl, th0, 4, lr=0.123, estimator="pathwise", progress=False)
        assert _stepper("adam", 0.123, 1.0, _Bowl.space)[1]._cache_size() == 1


def test_no_step_is_taken_from_a_minimum():
    """At the bowl's minimum every trial is worse: the line search alone would still move (it
    returns its last, shortest step), the acceptance keeps θ where it is."""
    th0 = np.asarray(_Bowl.centre, np.float32)
    for est in ("pathwise", "smoothing"):
        th, hist = descend(_Bowl(), th0, 5, lr=0.5, estimator=est, progress=False)
        assert float(_Bowl()(jnp.asarray(th), None)) <= float(_Bowl()(jnp.asarray(th0), None))
        assert all(h["trial_objective"] > 0 for h in hist if not h["accepted"])


def test_auto_estimator_alternates_while_steps_are_rejected():
    """Under ``auto`` a rejected pathwise step is followed by a smoothed one and a rejected
    smoothed step by a pathwise one, until ``max_rejections`` in a row stop the descent.  (It
    stayed on smoothing after the first rejection: at a kink of the sampled loop's cost, where
    the smoothed steps were rejected too, a make-run row stopped at 0.23 A/s of its 0.5 A/s.)"""
    th0 = np.asarray(_Bowl.centre, np.float32)  # the minimum: every trial is worse
    th, hist = descend(_Bowl(), th0, 20, lr=0.5, estimator="auto", smoothing=Smoothing(pairs=4), progress=False)
    steps = [h for h in hist if "estimator" in h]
    assert [h["estimator"] for h in steps] == ["pathwise", "smoothing"] * 3
    assert not any(h["accepted"] for h in steps) and hist[-1]["stopped"] == "6 steps in a row rejected"
    assert np.array_equal(np.asarray(th), th0)


def test_compiling_counts_xla_compile_seconds_inside_its_block():
    from tuning.compare import compiling

    c = float(np.random.default_rng().uniform(1, 2))  # a program no cache has seen
    f = jax.jit(lambda x: jnp.sin(x * c) + c)
    with compiling() as first:
        f(jnp.ones(7)).block_until_ready()
    with compiling() as again:  # compiled already
        f(jnp.ones(7)).block_until_ready()
    assert first["s"] > 0 and again["s"] == 0


def test_methods_table_compares_what_each_method_reached(tmp_path):
    from tuning.compare import compare

    base = TuneSettings(segments=1, segment_length=0.02, population=4, heldout_segments=1, heldout_n_M=1,
                        val_segments=1, n_M=1)
    rows = compare(float("inf"), {}, tmp_path, base=dataclasses.replace(base, iters=2),
                   names=["cem", "adam (auto gradients, the default)"], say=lambda m: None)
    assert [r["method"] for r in rows] == ["cem", "adam (auto gradients, the default)"]
    assert rows[0]["traj_s"] == pytest.approx(2 * 4 * 3 * 0.02) and rows[0]["descent_steps"] == 0
    assert rows[1]["traj_s"] >= 2 * 3 * 0.02 and rows[1]["descent_steps"] >= 1
    assert all(0 <= r["compile_s"] < r["wall_s"] for r in rows)
    text = (tmp_path / "methods.md").read_text()
    assert "| cem | 2 |" in text and (tmp_path / "cem" / "gains.json").exists()
    # gradient-only, the sign row descends the tanh surrogate (θ ends with log(k4/φ)) and exports the sign law
    log = [json.loads(line) for line in (tmp_path / "adam" / "tune_log.jsonl").read_text().splitlines()]
    assert {len(h["theta"]) for h in log if "theta" in h} == {6}
    row = load(tmp_path / "adam" / "gains.json")["rows"][0]
    assert row["switch"] == "sign" and row["branch"] == 0.0 and len(row["theta"]) == 5
