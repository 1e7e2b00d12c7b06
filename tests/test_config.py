import pytest

from ehajax import config_from_dict, load_config


def test_paper_config_file(tmp_path):
    s = config_from_dict(load_config("paper"))
    assert s.gains.k1 == pytest.approx(827.9166667)
    assert s.sim.friction == "off" and s.sim.n_steps == 100_000 and s.axis == 0


def test_control_rate_and_raw_gains():
    s = config_from_dict({"sim": {"control_rate": 10e3, "u_max": 0.01, "friction": "hard"},
                          "controller": {"k0": 837.0, "k1": 1760.0, "k2": 72.0833}})
    assert s.sim.control_every == 10 and s.sim.u_max == 0.01
    assert s.gains.k1 == 1760.0


def test_physical_plant_and_its_hydraulics():
    s = config_from_dict({"sim": {"plant": "physical"}, "hydraulics": {"Vt": 9e-5, "stroke": 0.08}})
    assert s.sim.plant == "physical" and s.hydraulics.Vt == 9e-5 and s.hydraulics.stroke == 0.08
    assert config_from_dict({}).sim.plant == "paper"


@pytest.mark.parametrize(
    "d,msg",
    [({"plnat": {}}, "unknown config table"), ({"plant": {"mass": 3}}, "unknown key"),
     ({"plant": {"m": "heavy"}}, "must be a number"), ({"controller": {"eigs": [-1, -2, -3], "k0": 1}}, "not both"),
     ({"reference": {"axis": "w"}}, "axis"), ({"reference": {"chen_start": [1, 2]}}, "chen_start"),
     ({"sim": {"precision": "f16"}}, "precision"), ({"sim": {"control_rate": 3e4}}, "whole number"),
     ({"controller": {"eigs": [1, -2, -3]}}, "Hurwitz"), ({"sim": {"plant": "real"}}, "plant must be one of"),
     ({"hydraulics": {"bulk": 1e9}}, "unknown key"), ({"hydraulics": {"k_stop": -1.0}}, "k_stop"),
     ({"sim": {"plant": "physical"}, "hydraulics": {"stroke": 0.3}}, "stroke")],
)
def test_bad_config(d, msg):
    with pytest.raises(ValueError, match=msg):
        config_from_dict(d)


def test_bad_toml(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[plant\nm = 1")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_config(f)


def test_a_setup_gives_its_scenario_on_its_axis_or_another():
    import numpy as np

    s = config_from_dict({"reference": {"axis": "y", "chen_start": [1.0, 2.0, 3.0]}, "plant": {"M": 120.0},
                          "sim": {"plant": "physical"}, "hydraulics": {"stroke": 0.08}})
    sc = s.scenario()
    assert sc.axis == 1 and np.asarray(sc.chen0).tolist() == [1.0, 2.0, 3.0]
    assert (sc.plant, sc.friction, sc.chen, sc.hydraulics) == (s.plant, s.friction, s.chen, s.hydraulics)
    assert float(sc.plant.M) == 120.0 and float(sc.hydraulics.stroke) == 0.08
    other = s.scenario(axis=2)  # another axis, the rest of the setup the same
    assert other.axis == 2 and np.asarray(other.chen0).tolist() == [1.0, 2.0, 3.0] and other.plant == s.plant
