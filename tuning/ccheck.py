"""Compile the C export of :mod:`tuning.ccode`, load it with ctypes and compare it with ehajax.

Two checks, both against the simulator itself:

* :func:`law_mismatch`: ``ehajax_u`` against :func:`ehajax.control` (float64) on random states,
  references and z0: the largest relative difference of u and of s = z4;
* :func:`closed_loop`: the JAX plant (:func:`ehajax.advance`) driven sample by sample by the
  compiled ``ehajax_step``, against the simulator's own closed loop on the same scenario: the
  RMS tracking error of both over the controller samples.

Both need ``jax_enable_x64`` (the reference is float64).
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ehajax as eh
from tuning.ccode import FILES, CSpec, render

__all__ = ["compiler", "build", "Compiled", "random_inputs", "law_mismatch", "closed_loop", "verify",
           "heldout_scenario", "CFLAGS", "TOLERANCE", "LOOP_TOLERANCE"]

CFLAGS = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC", "-shared")
_SHIM = """#include <stddef.h>
#include "ehajax_controller.h"
size_t ehajax_ctrl_size(void) { return EHAJAX_CTRL_SIZE; }
"""
_D4 = ctypes.c_double * 4
#: What :func:`verify` accepts: the law's relative difference per sample in double, relative to
#: the amplitude in float (see :func:`law_mismatch`); the closed loop's RMS within 1 %.
TOLERANCE = {"double": 1e-12, "float": 1e-5}
LOOP_TOLERANCE = 0.01


def compiler() -> str | None:
    """The C compiler: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH; ``None`` if none."""
    for name in filter(None, (os.environ.get("CC"), "cc", "gcc", "clang")):
        path = shutil.which(name)
        if path:
            return path
    return None


def build(src: Path | dict, out: Path | None = None, strict: bool = True) -> Path:
    """Compile an export (a folder holding :data:`~tuning.ccode.FILES`, or their ``{name: text}``)
    into a shared library with :data:`CFLAGS` (warnings are errors); returns its path.

    A small extra file returns ``EHAJAX_CTRL_SIZE`` so the caller can allocate the state.
    ``strict=False`` lets warnings pass (for code edited by hand, such as a test's mutation).
    """
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC, or install cc/gcc/clang)")
    work = Path(tempfile.mkdtemp(prefix="ehajax_c_")) if out is None else Path(out)
    work.mkdir(parents=True, exist_ok=True)  # the library is loaded from here: the caller removes it
    files = src if isinstance(src, dict) else {n: (Path(src) / n).read_text() for n in FILES}
    for name, text in {**files, "ehajax_sizes.c": _SHIM}.items():
        (work / name).write_text(text)
    lib = work / "libehajax_controller.so"
    flags = CFLAGS if strict else tuple(f for f in CFLAGS if f != "-Werror")
    cmd = [cc, *flags, "-o", str(lib), str(work / FILES[1]), str(work / "ehajax_sizes.c"), "-lm"]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{run.stderr}")
    return lib


class Compiled:
    """The loaded library: ``u(x, z0, ref)`` and a fresh controller per :meth:`controller`."""

    def __init__(self, path: Path):
        self.lib = lib = ctypes.CDLL(str(path))
        lib.ehajax_u.restype = ctypes.c_double
        lib.ehajax_u.argtypes = (_D4, ctypes.c_double, _D4, ctypes.POINTER(ctypes.c_double))
        lib.ehajax_step.restype = ctypes.c_double
        lib.ehajax_step.argtypes = (ctypes.c_void_p, _D4, _D4)
        lib.ehajax_init.argtypes = (ctypes.c_void_p,)
        lib.ehajax_ctrl_size.restype = ctypes.c_size_t
        self.ctrl_size = int(lib.ehajax_ctrl_size())

    @classmethod
    def of(cls, spec: CSpec) -> "Compiled":
        """Render, compile and load ``spec`` (built in a temporary folder, removed once loaded)."""
        with tempfile.TemporaryDirectory(prefix="ehajax_c_") as work:
            return cls(build(render(spec), Path(work)))

    def u(self, x, z0, ref):
        """``ehajax_u`` on each row: x (n, 4), z0 (n,), ref (n, 4) → (u (n,), s (n,))."""
        x, ref, z0 = np.asarray(x, float), np.asarray(ref, float), np.asarray(z0, float)
        u, s = np.empty(len(z0)), np.empty(len(z0))
        out = ctypes.c_double()
        for i in range(len(z0)):
            u[i] = self.lib.ehajax_u(_D4(*x[i]), z0[i], _D4(*ref[i]), ctypes.byref(out))
            s[i] = out.value
        return u, s

    def controller(self):
        """A fresh ``ehajax_ctrl`` (after ``ehajax_init``) and ``step(x, ref) → u`` on it."""
        state = ctypes.create_string_buffer(self.ctrl_size)
        self.lib.ehajax_init(state)

        def step(x, ref) -> float:
            return self.lib.ehajax_step(state, _D4(*np.asarray(x, float)), _D4(*np.asarray(ref, float)))

        return step


def random_inputs(n: int, seed: int = 0, model: eh.PlantParams = eh.PlantParams()):
    """Random (x (n, 4), z0 (n,), ref (n, 4)) over the ranges the loop visits and beyond:
    |x1|, |r| ≤ 5 cm, |x2|, |ṙ| ≤ 0.3 m/s, |x3| ≤ 0.95·Ps, |x4| ≤ 5 mm (a fifth of them within
    ±10 µm of the spool's zero, where the branch of (23) switches), |z0| ≤ 1e-5 m·s,
    |r̈| ≤ 10 m/s², |r⃛| ≤ 300 m/s³."""
    rng = np.random.default_rng(seed)
    u = lambda scale: rng.uniform(-scale, scale, n)  # noqa: E731
    x4 = np.where(rng.random(n) < 0.2, u(1e-5), u(5e-3))
    x = np.stack([u(0.05), u(0.3), u(0.95 * model.Ps), x4], -1)
    ref = np.stack([u(0.05), u(0.3), u(10.0), u(300.0)], -1)
    return x, u(1e-5), ref


def _check_x64():
    if not jax.config.jax_enable_x64:
        raise RuntimeError("the C checks compare against float64: jax.config.update('jax_enable_x64', True) first")


def law_mismatch(lib: Compiled, spec: CSpec, n: int = 10_000, seed: int = 0) -> dict:
    """Largest relative difference between ``ehajax_u`` and :func:`ehajax.control` (float64,
    clipped to the spec's u_max) on :func:`random_inputs`.

    Returns ``{"u", "s"}``: relative to |value| per sample (exact zeros compare absolutely);
    ``{"u_amp", "s_amp"}``: the largest difference relative to the largest |value| of the
    sample; and ``n``.  In float the per-sample figure is large where s lands near zero by the
    cancellation of its terms (each ~1e7 m/s³ on these inputs, float's 6e-8 of that is ~1 m/s³),
    so float is judged relative to the amplitude.
    """
    _check_x64()
    x, z0, ref = random_inputs(n, seed, spec.model)
    u_c, s_c = lib.u(x, z0, ref)
    u_j, s_j = eh.control(jnp.asarray(x), jnp.asarray(z0), jnp.asarray(ref), spec.model, spec.gains)
    u_j = np.asarray(u_j) if spec.u_max is None else np.clip(np.asarray(u_j), -spec.u_max, spec.u_max)
    rel = lambda a, b: float(np.max(np.abs(a - b) / np.where(b == 0, 1.0, np.abs(b))))  # noqa: E731
    amp = lambda a, b: float(np.max(np.abs(a - b)) / np.max(np.abs(b)))  # noqa: E731
    s_j = np.asarray(s_j)
    return {"u": rel(u_c, u_j), "s": rel(s_c, s_j), "u_amp": amp(u_c, u_j), "s_amp": amp(s_c, s_j), "n": n}

def closed_loop(lib: Compiled, spec: CSpec, scenario: eh.Scenario, T: float = 1.0, dt: float = 1e-5,
                friction: str = "hard") -> dict:
    """The compiled controller closing the JAX plant's loop against the simulator's own loop.

    Both run ``scenario`` (one, unbatched, no noise) for ``T`` seconds of RK4 at ``dt`` with the
    spec's rate, delay and current limit, in float64.  Returns the RMS tracking error of each
    over the controller samples [m], their relative difference, and the largest |Δu| [A].
    """
    _check_x64()
    if scenario.noise is not None:
        raise ValueError("closed_loop compares noise-free loops; the scenario has noise")
    every = eh.SimConfig.control_every_for(spec.rate_hz, dt)
    cfg = eh.SimConfig(T=T, dt=dt, control_every=every, friction=friction, u_max=spec.u_max, delay=spec.delay,
                       dtype="float64", record_every=every)
    traj = eh.simulate(spec.gains, dataclasses.replace(scenario, model=scenario.model or spec.model), cfg).trajectory
    e_sim = np.asarray(traj.x[:, 0] - traj.ref[:, 0])
    y = eh.initial_state(scenario, cfg)
    x, ref = eh.measure(y, scenario)
    step = lib.controller()
    n = cfg.n_steps // every
    e_c, u_c = np.empty(n + 1), np.empty(n)
    e_c[0] = float(x[0] - ref[0])
    for j in range(n):
        u_c[j] = step(x, ref)
        y, x, ref = eh.advance(y, u_c[j], scenario, cfg, j * every)
        e_c[j + 1] = float(x[0] - ref[0])
    rms_c, rms_sim = float(np.sqrt(np.mean(e_c**2))), float(np.sqrt(np.mean(e_sim**2)))
    # the simulator records the command computed at each sample; the applied one lags by the delay
    u_sim = np.asarray(traj.u[:n])
    u_applied = np.concatenate([np.repeat(u_sim[:1], spec.delay), u_sim[: n - spec.delay]]) if spec.delay else u_sim
    return {"rms_c": rms_c, "rms_sim": rms_sim, "rel_diff": abs(rms_c - rms_sim) / rms_sim,
            "max_du": float(np.max(np.abs(u_c - u_applied))), "samples": n}


def heldout_scenario(table: dict, row: int | None, spec: CSpec) -> eh.Scenario:
    """The closed-loop check's scenario for row ``row`` (default 0) of a gain table: held-out
    Chen segment 0 of the table's held-out seed on the x axis, the export's plant model at the
    middle of the row's M condition (300 N without one)."""
    prov = table.get("provenance") or {}
    lo, hi = ((table["rows"][row or 0].get("condition") or {}).get("M") or [300.0, 300.0])[:2]
    X = eh.sample_segments(1, seed=int((prov.get("heldout") or {}).get("seed", 0)), split="heldout")
    return eh.Scenario(chen0=X[0], axis=0, plant=dataclasses.replace(spec.model, M=0.5 * (lo + hi)))


def verify(spec: CSpec, scenario: eh.Scenario, n: int = 10_000, T: float = 1.0, say=print) -> bool:
    """Compile ``spec``, run :func:`law_mismatch` (unclipped, then clipped) and :func:`closed_loop`
    on ``scenario`` and say each figure against its tolerance; ``True`` if all hold."""
    tol = TOLERANCE[spec.precision]
    keys = ("u", "s") if spec.precision == "double" else ("u_amp", "s_amp")
    ok = True
    exported = Compiled.of(spec)
    checks = [("law (24) as exported", spec, exported)]
    if spec.u_max is not None:  # the limit hides the law wherever it clips: compare it unclipped too
        free = spec.replace(u_max=None)
        checks.insert(0, ("law (24), no current limit", free, Compiled.of(free)))
    for what, sp, lib in checks:
        m = law_mismatch(lib, sp, n)
        good = all(m[k] <= tol for k in keys)
        ok &= good
        say(f"{what}: {n} random inputs, largest relative difference u {m[keys[0]]:.2e}, s {m[keys[1]]:.2e} "
            f"({'per sample' if spec.precision == 'double' else 'of the amplitude'}; tolerance {tol:g}) "
            f"{'ok' if good else 'FAIL'}")
    loop = closed_loop(exported, spec, scenario, T)
    good = loop["rel_diff"] <= LOOP_TOLERANCE
    ok &= good
    say(f"closed loop, {loop['samples']} samples: RMS {loop['rms_c'] * 1e3:.6f} mm with the C controller, "
        f"{loop['rms_sim'] * 1e3:.6f} mm in the simulator (relative difference {loop['rel_diff']:.1e}, tolerance "
        f"{LOOP_TOLERANCE:g}), largest |du| {loop['max_du']:.1e} A {'ok' if good else 'FAIL'}")
    return bool(ok)
