import numpy as np
import pytest
from scipy import stats

from tuning.uncertainty import load_spec, spec_from_dict, unit_samples


def test_shipped_spec_parses_and_names_its_uncertain_values():
    spec = load_spec("uncertainty")
    assert spec.method == "lhs" and spec.segments == 3 and spec.digital.delay == 1
    assert {"plant.m", "plant.bulk", "plant.M", "friction.Fc", "disturbance.step", "disturbance.freq"} <= set(spec.uncertain)
    assert spec.value("noise.x3").dist is None and spec.value("noise.x3").a == 2e4


def test_same_seed_same_samples_other_seed_other_samples():
    spec = load_spec("uncertainty")
    a, b, c = spec.sample(50, 3), spec.sample(50, 3), spec.sample(50, 4)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["plant.m"], c["plant.m"])


@pytest.mark.parametrize("n, d", [(10, 3), (257, 5)])
def test_latin_hypercube_hits_every_stratum_once(n, d):
    u = unit_samples(n, d, seed=1, method="lhs")
    assert u.shape == (n, d) and np.all((u > 0) & (u < 1))
    for j in range(d):
        assert sorted(np.floor(u[:, j] * n).astype(int)) == list(range(n))
    r = unit_samples(n, d, seed=1, method="random")
    assert any(sorted(np.floor(r[:, j] * n).astype(int)) != list(range(n)) for j in range(d))


@pytest.mark.parametrize("method", ["lhs", "random"])
def test_draws_follow_the_stated_distributions(method):
    """Kolmogorov–Smirnov against scipy.stats: uniform relative, normal absolute, lognormal."""
    spec = spec_from_dict({"sampling": {"method": method}, "plant": {
        "m": {"dist": "uniform", "rel": 0.2},
        "Ps": {"dist": "normal", "mean": 1e7, "sd": 2e5},
        "alpha": {"dist": "lognormal", "rel": 0.25}}})
    x = spec.sample(4000, 7)
    assert stats.kstest(x["plant.m"], stats.uniform(24 * 0.8, 24 * 0.4).cdf).pvalue > 1e-3
    assert stats.kstest(x["plant.Ps"], stats.norm(1e7, 2e5).cdf).pvalue > 1e-3
    assert stats.kstest(x["plant.alpha"], stats.lognorm(0.25, scale=1.51e10).cdf).pvalue > 1e-3
    assert np.all(x["plant.ks"] == 1610.0)  # not in the spec: the nominal value


def test_static_friction_is_raised_to_coulomb():
    spec = spec_from_dict({"friction": {"Fc": {"dist": "uniform", "low": 50, "high": 150},
                                        "Fs": {"dist": "uniform", "low": 40, "high": 250}}})
    x = spec.sample(500, 0)
    assert np.all(x["friction.Fs"] >= x["friction.Fc"]) and np.any(x["friction.Fs"] == x["friction.Fc"])


@pytest.mark.parametrize("d, match", [
    ({"plantt": {}}, "unknown uncertainty-spec table"),
    ({"plant": {"mass": 3.0}}, "unknown key"),
    ({"plant": {"m": {"dist": "gauss", "rel": 0.1}}}, "dist must be one of"),
    ({"plant": {"m": {"dist": "normal", "mean": 24}}}, "needs"),
    ({"plant": {"m": {"dist": "uniform", "low": 30, "high": 20}}}, "low must be < high"),
    ({"plant": {"m": {"dist": "normal", "rel": -0.1}}}, "rel must be > 0"),
    ({"disturbance": {"step": {"dist": "uniform", "rel": 0.1}}}, "has none"),
    ({"plant": {"m": "heavy"}}, "must be a finite number"),
    ({"plant": {"m": {"dist": "normal", "mean": 24, "sd": 30}}}, "outside its domain"),
    ({"reference": {"segments": 0}}, "segments"),
    ({"digital": {"rate_hz": 3e4}}, "whole number"),
    ({"digital": {"delay": -1}}, "delay"),
    ({"sampling": {"method": "sobol"}}, "method"),
])
def test_bad_spec_raises_a_clear_error(d, match):
    with pytest.raises(ValueError, match=match):
        spec = spec_from_dict(d)
        spec.sample(2000, 0)


def test_bulk_factor_scales_alpha_beta_and_gamma_together():
    """α, β, γ are all ∝ βe/Vt (eq 6): ``plant.bulk`` multiplies the three, so the flow-to-velocity
    ratio γ/α keeps its own spread only."""
    from tuning.uncertainty import scenario_fields

    spec = spec_from_dict({"plant": {"bulk": {"dist": "lognormal", "rel": 0.25}, "gamma": {"dist": "normal", "rel": 0.05}}})
    d = spec.sample(400, 1)
    f = scenario_fields(d, np.arange(400), np.zeros((400, 2), np.uint32), np.float64)
    np.testing.assert_allclose(f["plant"].alpha, 1.51e10 * d["plant.bulk"], rtol=1e-12)
    np.testing.assert_allclose(f["plant"].beta, 1.0 * d["plant.bulk"], rtol=1e-12)
    np.testing.assert_allclose(f["plant"].gamma, d["plant.gamma"] * d["plant.bulk"], rtol=1e-12)
    ratio = f["plant"].gamma / f["plant"].alpha
    assert np.std(np.log(ratio)) < 0.07 < np.std(np.log(f["plant"].alpha))
    assert f["model"].alpha == 1.51e10  # the controller keeps the nominal model
