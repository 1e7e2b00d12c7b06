"""Robust tuning (tuning/robust.py, ``eha tune --uncertainty``): streams disjoint from the
sweep's, the CVaR term against a direct computation, and a reproducible table."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import ehajax as eh

from tuning.cli import main
from tuning.objective import aggregate_costs, cvar
from tuning.robust import STREAMS, failure_summary, plant_batch
from tuning.table import load
from tuning.uncertainty import load_spec

SPEC = load_spec("uncertainty")
UNCERTAIN_PLANT = ("m", "ks", "bd", "alpha", "beta", "gamma", "Ps", "an", "bn", "cn", "M")


def _values(sc):
    return {k: np.asarray(getattr(sc.plant, k), np.float64) for k in UNCERTAIN_PLANT}


def test_training_plants_never_coincide_with_sweep_samples():
    sweep = [SPEC.sample(2000, seed) for seed in range(3)]
    sweep_chen = {tuple(np.round(c, 9)) for seed in range(3)
                  for c in eh.sample_segments(SPEC.segments, seed=seed, split="sweep")}
    for seed in range(3):
        for stream in STREAMS:
            for step in (0, 1, 7):
                sc = plant_batch(SPEC, 64, seed, stream, step, dtype=np.float64)
                for k, v in _values(sc).items():
                    for d in sweep:
                        assert not np.isin(v, d[f"plant.{k}"]).any(), (seed, stream, step, k)
                assert not {tuple(np.round(c, 9)) for c in np.asarray(sc.chen0)} & sweep_chen
    # and the streams differ from each other and from step to step
    a, b, c = (_values(plant_batch(SPEC, 64, 0, s, k, dtype=np.float64))["alpha"]
               for s, k in (("train", 0), ("train", 1), ("val", 0)))
    assert not (np.isin(a, b).any() or np.isin(a, c).any())


def test_plant_batch_is_reproducible_and_keeps_the_nominal_model():
    x, y = plant_batch(SPEC, 16, 3, "train", 5), plant_batch(SPEC, 16, 3, "train", 5)
    for k in UNCERTAIN_PLANT:
        np.testing.assert_array_equal(getattr(x.plant, k), getattr(y.plant, k))
    np.testing.assert_array_equal(x.noise.key, y.noise.key)
    assert x.model.alpha == 1.51e10 and x.disturbance is not None and x.noise is not None
    assert np.all(np.asarray(x.noise.key)[:, 0] >= 0x80000000)  # the sweep's first word is its seed
    with pytest.raises(ValueError, match="stream must be one of"):
        plant_batch(SPEC, 4, 0, "sweep")


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.37, 1.0])
def test_cvar_is_the_mean_of_the_worst_fraction(alpha):
    J = np.random.default_rng(2).lognormal(size=101)
    k = int(np.ceil(alpha * J.size))
    want = np.sort(J)[-k:].mean()
    assert float(cvar(jnp.asarray(J), alpha)) == pytest.approx(want, rel=1e-12)
    assert float(aggregate_costs(jnp.asarray(J), "mean_cvar", alpha)) == pytest.approx(J.mean() + want, rel=1e-12)
    with pytest.raises(ValueError):
        cvar(jnp.asarray(J), 0.0)


def test_failure_summary_counts_divergence_and_the_threshold():
    class M:
        rms_error = np.array([1e-3, 3e-3, 0.5e-3, 1e-3])
        diverged = np.array([False, False, False, True])

    d = failure_summary(M, 2.0)
    assert d["n_failed"] == 2 and d["failure_rate"] == 0.5 and d["rms_max_mm"] == pytest.approx(3.0)


TINY = ["tune", "--uncertainty", "uncertainty", "--chattering-budgets", "0.5", "--iters", "3", "--plants", "4",
        "--segments", "1", "--segment-length", "0.02", "--heldout-segments", "1", "--heldout-plants", "8", "--quiet"]


def test_a_fixed_seed_gives_the_same_robust_table_twice(tmp_path):
    tables = []
    for run in ("a", "b"):
        assert main([*TINY, "--out", str(tmp_path / run)]) == 0
        tables.append(load(tmp_path / run / "gains.json"))
    a, b = tables
    keys = ("k0", "k1", "k2", "k3", "k4", "phi", "theta")
    assert [{k: r[k] for k in keys} for r in a["rows"]] == [{k: r[k] for k in keys} for r in b["rows"]]
    prov = a["provenance"]
    assert prov["uncertainty"]["spec"] == "uncertainty" and prov["uncertainty"]["plants_per_step"] == 4
    assert prov["settings"]["objective"] == "mean_cvar" and prov["train"]["delay_samples"] == 1  # the spec's delay
    assert prov["weights"]["x3_over"] == 1.0  # the robust default (tuning.tune: measured)
    assert a["rows"][0]["metrics"]["train"]["budget_rate_per_s"] <= 0.5 * (1 + 1e-5)  # on the nominal budget batch
    drawn = a["rows"][0]["metrics"]["drawn_plants"]
    assert drawn["n"] == 8 and 0 <= drawn["failure_rate"] <= 1
    val = json.loads((tmp_path / "a" / "validation.json").read_text())[0]
    assert set(val["drawn_plants"]) >= {"paper placed (sign)"}
    assert "plants drawn from the uncertainty spec" in (tmp_path / "a" / "validation.md").read_text()
    # each descent step drew its own plants: the logged objectives are of different batches
    steps = [json.loads(x) for x in (tmp_path / "a" / "tune_log.jsonl").read_text().splitlines()]
    assert len({h["objective"] for h in steps if "objective" in h and "final" not in h}) >= 2


def test_uncertainty_and_schedule_do_not_combine(capsys, tmp_path):
    assert main([*TINY, "--schedule", "M=0,600", "--out", str(tmp_path)]) == 2
    assert "does not combine with --schedule" in capsys.readouterr().err
