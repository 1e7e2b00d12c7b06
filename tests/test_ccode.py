"""The C99 export (tuning/ccode.py), compiled and compared with ehajax (tuning/ccheck.py).

Gains are placed here, not read from results/, so the tests do not depend on a tuning run: a
tanh row like the tuned 0.5 A/s one (eigenvalues near −220, k4 = 4.1e8, φ = 5.9e5, branch
blended over 3 mm) and a sign row like the tuned sign law.
"""

import json
import re

import numpy as np
import pytest

import ehajax as eh
from tuning.ccheck import LOOP_TOLERANCE, TOLERANCE, Compiled, build, closed_loop, compiler, law_mismatch, random_inputs
from tuning.ccode import FILES, CSpec, render, spec_from_table, write
from tuning.cli import main
from tuning.table import dumps_json, row_from_gains

needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler (cc, gcc or clang) on the PATH; set CC")

TANH = eh.place(np.array([-227.0, -221.0, -215.0]), eh.PlantParams(), k3=220.0, k4=4.1e8, phi=5.9e5,
                switch="tanh", branch=3e-3)
SIGN = eh.place(np.array([-160.0, -150.0, -140.0]), eh.PlantParams(), k3=170.0, k4=1.9e8, switch="sign")
LAWS = {"sign": SIGN, "tanh": TANH, "sat": TANH.replace(switch="sat"), "tanh, sgn branch": TANH.replace(branch=0.0)}


def _spec(g, **kw):
    return CSpec(gains=g, **kw)


def test_export_is_plain_c99_with_the_row_baked_in():
    files = render(_spec(TANH, delay=1, source="test"))
    assert tuple(files) == FILES
    src, hdr = files["ehajax_controller.c"], files["ehajax_controller.h"]
    assert set(re.findall(r"#include\s*(\S+)", src)) == {"<math.h>", "<stddef.h>", '"ehajax_controller.h"'}
    assert not re.findall(r"#include", hdr)
    assert not re.search(r"\b(malloc|calloc|free|printf|static\s+double\s+\w+\s*=)", src)
    for proto in ("double ehajax_u(const double x[4], double z0, const double ref[4], double *s);",
                  "void ehajax_init(ehajax_ctrl *c);",
                  "double ehajax_step(ehajax_ctrl *c, const double x[4], const double ref[4]);"):
        assert proto in hdr
    assert f"#define K4 R({TANH.k4!r})" in src and f"#define PHI R({TANH.phi!r})" in src
    assert "#define EHAJAX_DELAY 1" in hdr and "#define EHAJAX_U_MAX 0.01" in hdr and "#define EHAJAX_TS 0.0001" in hdr
    assert "EHAJAX_U_MAX" not in render(_spec(TANH, u_max=None))["ehajax_controller.c"]


@needs_cc
@pytest.mark.parametrize("law", list(LAWS))
@pytest.mark.parametrize("limit", [None, 0.01])
def test_compiled_law_equals_ehajax_in_double(law, limit):
    spec = _spec(LAWS[law], u_max=limit)
    m = law_mismatch(Compiled.of(spec), spec, 10_000)
    assert m["u"] <= TOLERANCE["double"] and m["s"] <= TOLERANCE["double"], m


@needs_cc
@pytest.mark.parametrize("law", ["sign", "tanh", "sat"])
def test_compiled_law_in_float_within_1e5_of_the_amplitude(law):
    spec = _spec(LAWS[law], u_max=None, precision="float")
    m = law_mismatch(Compiled.of(spec), spec, 10_000)
    assert m["u_amp"] <= TOLERANCE["float"] and m["s_amp"] <= TOLERANCE["float"], m
    assert m["s_amp"] > 1e-9  # it really ran in float


# One coefficient changed: the paper's two typos, and k3 off by one part in 1e9.
MUTATIONS = {
    "f3 z0 coefficient as printed": ("(BETA - K2) * K0", "BETA * K0"),
    "d3 last term as printed": ("(BETA + A22) * r2 - r3", "(BETA + A22) * r2 - r2"),
    "k3 + 1e-9": (f"#define K3 R({TANH.k3!r})", f"#define K3 R({TANH.k3 * (1 + 1e-9)!r})"),
}


@needs_cc
@pytest.mark.parametrize("name", list(MUTATIONS))
def test_the_comparison_fails_when_one_coefficient_changes(name, tmp_path):
    spec = _spec(TANH, u_max=None)
    files = render(spec)
    old, new = MUTATIONS[name]
    assert files["ehajax_controller.c"].count(old) == 1
    files["ehajax_controller.c"] = files["ehajax_controller.c"].replace(old, new)
    m = law_mismatch(Compiled(build(files, tmp_path, strict=False)), spec, 2000)
    assert m["s"] > 1e3 * TOLERANCE["double"], m


@needs_cc
@pytest.mark.parametrize("delay", [0, 2])
def test_step_integrates_by_the_trapezoid_and_delays_by_whole_samples(delay):
    spec = _spec(TANH, u_max=None, delay=delay, rate_hz=5000.0)
    lib = Compiled.of(spec)
    x, _, ref = random_inputs(6, seed=3)
    e = x[:, 0] - ref[:, 0]
    z0 = np.concatenate([[0.0], np.cumsum(0.5 / 5000.0 * (e[1:] + e[:-1]))])
    want, _ = lib.u(x, z0, ref)
    step = lib.controller()
    got = np.array([step(x[j], ref[j]) for j in range(6)])
    expect = np.concatenate([np.repeat(want[:1], delay), want[: 6 - delay]])
    np.testing.assert_allclose(got, expect, rtol=1e-15)
    assert len(set(np.round(want, 12))) == 6  # distinct commands, so the shift is visible


@needs_cc
@pytest.mark.parametrize("law", ["sign", "tanh"])
@pytest.mark.parametrize("delay", [0, 1])
def test_compiled_controller_closes_the_loop_like_the_simulator(law, delay):
    """10 kHz, ±10 mA, hard friction, 1 s of a held-out segment: the JAX plant driven sample by
    sample by ehajax_step tracks within 1 % RMS of the simulator's own loop."""
    spec = _spec(LAWS[law], delay=delay)
    X = eh.sample_segments(1, seed=0, split="heldout")
    sc = eh.Scenario(chen0=X[0], axis=0, plant=eh.PlantParams(M=300.0))
    r = closed_loop(Compiled.of(spec), spec, sc, T=1.0)
    assert r["rms_sim"] < 2e-3  # a working controller, not a diverged pair
    assert r["rel_diff"] <= LOOP_TOLERANCE, r


def _table(tmp_path, rows=(SIGN, TANH)):
    prov = {"plant": {"m": 24.0, "alpha": 1.4e10}, "u_max": 0.02, "version": "t", "git_commit": "abc",
            "heldout": {"control_rate_hz": 5000.0, "delay_samples": 1, "seed": 0}}
    body = [row_from_gains(g, {"M": [0, 600], "chattering_budget": None if g.switch == "sign" else 0.5}, {})
            for g in rows]
    path = tmp_path / "gains.json"
    path.write_text(dumps_json(prov, body))
    return path


def test_spec_takes_model_rate_delay_and_limit_from_the_table(tmp_path):
    table = json.loads(_table(tmp_path).read_text())
    s = spec_from_table(table, 1)
    assert s.gains.switch == "tanh" and s.gains.k4 == TANH.k4
    assert (s.model.alpha, s.model.m, s.model.Ps) == (1.4e10, 24.0, eh.PlantParams().Ps)
    assert (s.rate_hz, s.delay, s.u_max) == (5000.0, 1, 0.02)
    s = spec_from_table(table, 0, rate_hz=1e4, delay=0, u_max=None, precision="float")
    assert (s.rate_hz, s.delay, s.u_max, s.precision) == (1e4, 0, None, "float")
    with pytest.raises(ValueError, match="has 2 rows; choose one with --row N:\n  row 0: sign"):
        spec_from_table(table)
    with pytest.raises(ValueError, match="row 5 out of range"):
        spec_from_table(table, 5)


@pytest.mark.parametrize("kw", [dict(rate_hz=0.0), dict(delay=-1), dict(delay=1.5), dict(u_max=-1.0),
                                dict(precision="half")])
def test_bad_spec_raises(kw):
    with pytest.raises(ValueError):
        CSpec(gains=TANH, **kw)


def test_cli_writes_the_export(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["export", str(_table(tmp_path)), "--format", "c", "--row", "1", "--out", str(out),
                 "--delay", "0", "--u-max", "none"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    hdr = (out / FILES[0]).read_text()
    assert "#define EHAJAX_DELAY 0" in hdr and "no current limit" in hdr and "gains.json row 1" in hdr
    assert "tanh law, 5000 Hz, delay 0 sample(s), no current limit, double" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--format", "c"], "give the folder with --out DIR"),
    (["--format", "c", "--out", "D"], "has 2 rows; choose one with --row N"),
    (["--format", "c", "--out", "D", "--row", "0", "--u-max", "lots"], "--u-max must be a current"),
    (["--format", "csv", "--row", "1"], "--row only applies to --format c"),
])
def test_cli_export_errors(tmp_path, capsys, args, message):
    args = [a.replace("D", str(tmp_path / "c")) if a == "D" else a for a in args]
    assert main(["export", str(_table(tmp_path)), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


@needs_cc
def test_cli_check_compiles_and_passes(tmp_path, capsys):
    assert main(["export", str(_table(tmp_path, rows=(TANH,))), "--format", "c", "--out", str(tmp_path / "c"),
                 "--u-max", "0.01", "--rate", "10000", "--check"]) == 0
    out = capsys.readouterr().out
    assert out.count(" ok") == 3 and "FAIL" not in out


def test_write_creates_the_folder(tmp_path):
    paths = write(_spec(SIGN), tmp_path / "a" / "b")
    assert [p.name for p in paths] == list(FILES) and all(p.read_text() for p in paths)
