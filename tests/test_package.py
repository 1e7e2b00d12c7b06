"""The package outside the checkout: a built wheel, installed into a fresh venv, runs from a
temporary folder with its built-in configs.

The wheel is built from a copy of the sources (pip's in-tree build would leave build/ and
*.egg-info in the checkout).  It is installed without its dependencies: jax, optax, numpy,
matplotlib and tqdm come from this test's environment through a path file, so the test needs
no network beyond what the build backend needs (setuptools, like ``make test`` itself).
"""

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, timeout=600):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pkg")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for pkg in ("ehajax", "tuning"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    build = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src], tmp)
    wheels = list((tmp / "dist").glob("ehajax-*.whl"))
    assert len(wheels) == 1, build
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", venv], tmp)
    py = venv / "bin" / "python"
    _run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheels[0]], tmp)
    site = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp).strip()
    Path(site, "_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run = tmp / "elsewhere"
    run.mkdir()
    return wheels[0], venv, run


def test_wheel_ships_both_packages_and_the_configs(installed):
    wheel, _, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"ehajax/configs/paper.toml", "ehajax/configs/uncertainty.toml", "tuning/cli.py", "ehajax/loop.py",
            "tuning/ccode.py"} <= names


def test_installed_package_runs_from_a_temporary_folder(installed):
    _, venv, run = installed
    where = _run([venv / "bin" / "python", "-c", "import ehajax, tuning; print(ehajax.__file__, tuning.__file__)"], run)
    assert all(str(venv) in p for p in where.split()), where  # the wheel's copy, not the checkout
    assert "paper" in _run([venv / "bin" / "eha", "config"], run)
    _run([venv / "bin" / "eha", "simulate", "--config", "paper", "--T", "0.02", "--json", "m.json"], run)
    assert json.loads((run / "m.json").read_text())["rms_error"] > 0
    _run([venv / "bin" / "eha", "sweep", "--gains", "paper", "--samples", "4", "--sensitivity-samples", "0",
          "--out", "sweep", "--quiet"], run)
    summary = json.loads((run / "sweep" / "summary.json").read_text())
    assert summary and (run / "sweep" / "samples.csv").is_file()


def _release(v):
    return tuple(int(p) for p in v.split(".")[:3] if p.isdigit())


def test_the_jax_pin_admits_the_installed_jax_and_the_next_minor():
    import tomllib

    import jax

    spec = next(d for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
                if d.startswith("jax"))
    bounds = {m[1]: _release(m[2]) for m in (re.fullmatch(r"(>=|<)([\d.]+)", c) for c in spec[3:].split(","))}
    assert set(bounds) == {">=", "<"}, spec
    assert bounds[">="] <= _release(jax.__version__) < bounds["<"]
    # the accelerator image has jax 0.11: the pin must let pip keep it there
    assert bounds[">="] <= (0, 11) < bounds["<"]


def test_a_deprecation_warning_from_the_package_fails_the_tests():
    import warnings

    # pyproject's filterwarnings turns a DeprecationWarning raised in ehajax or tuning into an
    # error, so a deprecated JAX API the code calls shows here before a jax release removes it
    for module in ("ehajax.loop", "tuning.optimize"):
        with pytest.raises(DeprecationWarning):
            warnings.warn_explicit("deprecated", DeprecationWarning, "f.py", 1, module=module)
    with pytest.warns(DeprecationWarning):  # another library's stays a warning
        warnings.warn_explicit("deprecated elsewhere", DeprecationWarning, "f.py", 1, module="somelib")
