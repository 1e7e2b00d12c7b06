"""Identity tests run in float64; tests that need float32 ask SimConfig for it.

The session compiles into a persistent compilation cache of its own (a fresh folder, removed at
exit): many tests run the same programs through fresh ``jax.jit`` wrappers (a tune per test, the
CLI in a subprocess), and XLA:CPU compiling was about half of their time (a tiny tune: 77
compiles, 60 of its 120 s).  Every program is still compiled once per session.

The tests' XLA runs small loops as one compiled function, as `eha` has it
(:data:`tuning.host.SMALL_LOOP_BYTES`), here and in the tests' subprocesses, so that what they
check is what `eha` runs.
"""

import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile

import jax
import pytest

from tuning.host import SMALL_LOOP_BYTES, with_small_loops

# before JAX starts its backend (the first array); a subprocess inherits it, and `eha` keeps it
os.environ["XLA_FLAGS"] = with_small_loops(os.environ.get("XLA_FLAGS", ""), SMALL_LOOP_BYTES)
jax.config.update("jax_enable_x64", True)

_CACHE = tempfile.mkdtemp(prefix="ehajax-test-jax-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
# each setting once: in this process's config, and in the environment (its name upper-cased)
# for the tests that run eha in a subprocess
for _name, _value in {"jax_compilation_cache_dir": _CACHE, "jax_persistent_cache_min_compile_time_secs": 0.0,
                      "jax_persistent_cache_min_entry_size_bytes": 0}.items():
    jax.config.update(_name, _value)
    os.environ[_name.upper()] = str(_value)


@pytest.fixture(autouse=True)
def _xla_flags_restored(monkeypatch):
    """An `eha` command run in this process (``main([...])``) rewrites ``XLA_FLAGS``
    (:func:`tuning.host.use_host_cores`; `eha sweep` adds multi-output fusion): each test ends
    with the suite's flags again, so a later test's subprocess starts from them."""
    monkeypatch.setenv("XLA_FLAGS", os.environ["XLA_FLAGS"])


@pytest.fixture
def on_host_devices():
    """``run(n_dev, script)``: ``script`` in a fresh Python with ``n_dev`` forced host CPU devices
    (a device count is fixed once JAX starts, so not in this process); its last line of stdout,
    parsed as JSON."""
    def run(n_dev: int, script: str):
        flags = with_small_loops(f"--xla_force_host_platform_device_count={n_dev}", SMALL_LOOP_BYTES)
        env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    return run
