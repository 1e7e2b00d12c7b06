"""TOML configuration ↔ parameter objects.

A config file has up to six tables; every key is optional and defaults to the paper::

    [plant]       # PlantParams fields: m, ks, bd, Ps, area, alpha, beta, gamma, an, bn, cn, tau, Ka, M
    [friction]    # FrictionParams fields: Fc, Fs, vs, dv, v_smooth
    [hydraulics]  # HydraulicParams fields of the physical plant: Vt, Pt, p_cav, stroke, k_stop, ...
    [reference]   # axis = "x"|"y"|"z", chen_start = [x, y, z], a, b, c, scale
    [controller]  # eigs = [l1, l2, l3]  or  k0, k1, k2;  k3, k4, phi, switch, branch
    [sim]         # T, dt, control_rate (Hz), friction = "off"|"hard"|"smooth", u_max, precision,
                  # plant = "paper"|"physical"

Unknown tables or keys raise ``ValueError`` naming them, so a typo never passes silently.

Built-in files ship with the package (``ehajax/configs/``) and are found by name wherever the
command runs: ``paper`` (this format, the paper's scenario) and ``uncertainty`` (the default
uncertainty spec of ``eha sweep``, format in ``tuning/uncertainty.py``).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .gains import PAPER_EIGS, Gains, place
from .loop import Scenario, SimConfig
from .params import FrictionParams, PlantParams
from .physical import HydraulicParams, derived
from .reference import AXES, PAPER_CHEN_START, ChenParams

__all__ = ["Setup", "load_config", "config_from_dict", "check_tables", "read_toml", "find_config", "builtin_configs",
           "PRECISIONS"]

PRECISIONS = {"f32": "float32", "f64": "float64"}
_PLANT = tuple(f.name for f in dataclasses.fields(PlantParams))
_FRICTION = tuple(f.name for f in dataclasses.fields(FrictionParams))
_CHEN = tuple(f.name for f in dataclasses.fields(ChenParams))
_HYDRAULICS = tuple(f.name for f in dataclasses.fields(HydraulicParams))
_KEYS = {
    "plant": _PLANT,
    "friction": _FRICTION,
    "hydraulics": _HYDRAULICS,
    "reference": ("axis", "chen_start") + _CHEN,
    "controller": ("eigs", "k0", "k1", "k2", "k3", "k4", "phi", "switch", "branch"),
    "sim": ("T", "dt", "control_rate", "friction", "u_max", "precision", "record_every", "plant"),
}


@dataclasses.dataclass(frozen=True)
class Setup:
    """Everything one simulation needs, built from a config dict."""

    plant: PlantParams
    friction: FrictionParams
    chen: ChenParams
    gains: Gains
    sim: SimConfig
    axis: int
    chen_start: tuple
    hydraulics: HydraulicParams = HydraulicParams()

    def scenario(self, axis: int | None = None) -> Scenario:
        """The one-trajectory :class:`Scenario` of this setup: its Chen start, plant, friction,
        reference and hydraulic parameters, on its reference axis or on ``axis`` (0, 1, 2 = x, y, z)."""
        return Scenario(chen0=jnp.asarray(self.chen_start), axis=self.axis if axis is None else axis, plant=self.plant,
                        friction=self.friction, chen=self.chen, hydraulics=self.hydraulics)


def _float(section, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"[{section}] {key} must be a number, got {v!r}")
    return float(v)


def _build(section: str, make, *args, **kw):
    """``make(*args, **kw)``, its ``ValueError`` prefixed with the table it came from."""
    try:
        return make(*args, **kw)
    except ValueError as e:
        raise ValueError(f"[{section}] {e}") from None


def check_tables(d: dict, keys: dict, what: str = "config") -> None:
    """``ValueError`` naming any table of ``d`` not in ``keys`` or key not in ``keys[table]``."""
    for section, table in d.items():
        if section not in keys:
            raise ValueError(f"unknown {what} table [{section}] (known: {', '.join(keys)})")
        if not isinstance(table, dict):
            raise ValueError(f"[{section}] must be a table")
        unknown = sorted(set(table) - set(keys[section]))
        if unknown:
            raise ValueError(f"unknown key(s) in [{section}]: {', '.join(unknown)} (known: {', '.join(keys[section])})")


def config_from_dict(d: dict) -> Setup:
    """Build a :class:`Setup` from nested tables (as parsed from TOML); ``ValueError`` on bad input."""
    check_tables(d, _KEYS)
    get = lambda s: d.get(s, {})  # noqa: E731

    plant = _build("plant", PlantParams, **{k: _float("plant", k, v) for k, v in get("plant").items()})
    friction = _build("friction", FrictionParams, **{k: _float("friction", k, v) for k, v in get("friction").items()})
    hydraulics = _build("hydraulics", HydraulicParams,
                        **{k: _float("hydraulics", k, v) for k, v in get("hydraulics").items()})
    ref = dict(get("reference"))
    axis_name = ref.pop("axis", "x")
    if axis_name not in AXES:
        raise ValueError(f"[reference] axis must be one of x, y, z, got {axis_name!r}")
    start = ref.pop("chen_start", PAPER_CHEN_START)
    try:
        start = tuple(float(v) for v in start)
    except (TypeError, ValueError):
        raise ValueError(f"[reference] chen_start must be 3 numbers, got {start!r}") from None
    if len(start) != 3 or not np.all(np.isfinite(start)):
        raise ValueError(f"[reference] chen_start must be 3 finite numbers, got {start!r}")
    chen = _build("reference", ChenParams, **{k: _float("reference", k, v) for k, v in ref.items()})

    c = dict(get("controller"))
    extra = {k: _float("controller", k, c.pop(k)) for k in ("k3", "k4", "phi") if k in c}
    switch = c.pop("switch", "sign")
    if "branch" in c:
        extra["branch"] = _float("controller", "branch", c.pop("branch"))
    if "eigs" in c and any(k in c for k in ("k0", "k1", "k2")):
        raise ValueError("give either [controller] eigs or k0/k1/k2, not both")
    if "eigs" in c or not any(k in c for k in ("k0", "k1", "k2")):
        eigs = c.pop("eigs", PAPER_EIGS)
        try:
            eigs = np.asarray([complex(v) for v in eigs])
        except (TypeError, ValueError):
            raise ValueError(f"[controller] eigs must be 3 numbers, got {eigs!r}") from None
        if np.all(eigs.imag == 0):
            eigs = eigs.real
        gains = _build("controller", place, eigs, plant, switch=switch, **extra)
    else:
        ks = {k: _float("controller", k, c.pop(k)) for k in ("k0", "k1", "k2") if k in c}
        gains = _build("controller", Gains, switch=switch, **ks, **extra)

    s = dict(get("sim"))
    dt = _float("sim", "dt", s.pop("dt", 1e-5))
    precision = s.pop("precision", "f32")
    if precision not in PRECISIONS:
        raise ValueError(f"[sim] precision must be f32 or f64, got {precision!r}")
    if "control_rate" in s:
        s["control_every"] = _build("sim", SimConfig.control_every_for,
                                    _float("sim", "control_rate", s.pop("control_rate")), dt)
    if "u_max" in s:
        s["u_max"] = _float("sim", "u_max", s["u_max"])
    if "T" in s:
        s["T"] = _float("sim", "T", s["T"])
    sim = _build("sim", SimConfig, dt=dt, dtype=PRECISIONS[precision], **s)
    if sim.plant == "physical":
        _build("hydraulics", derived, plant, hydraulics)  # the stroke must fit the chambers: say so now
    return Setup(plant, friction, chen, gains, sim, AXES[axis_name], start, hydraulics)


def builtin_configs() -> dict[str, Path]:
    """The configs shipped with the package: name → path (``paper``, ``uncertainty``)."""
    folder = importlib.resources.files("ehajax") / "configs"
    return {Path(f.name).stem: Path(str(f)) for f in sorted(folder.iterdir(), key=lambda f: f.name)
            if f.name.endswith(".toml")}


def find_config(name_or_path, what: str = "config file") -> Path:
    """A config's path: ``name_or_path`` itself if that file exists, else the built-in config of
    that name (``"paper"``, ``"uncertainty.toml"``); ``ValueError`` naming both otherwise."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    builtin = builtin_configs()
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    if path.parent == Path(".") and stem in builtin:
        return builtin[stem]
    raise ValueError(f"{what} not found: {name_or_path} (built in: {', '.join(builtin)})")


def read_toml(path, what: str = "config file") -> dict:
    """Parse a TOML file (a path, or the name of a built-in config) into nested tables
    (``ValueError`` with the file name on bad TOML)."""
    path = find_config(path, what)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"invalid TOML in {path}: {e}") from None


def load_config(path) -> dict:
    """Parse a config TOML file into nested tables, and check it: ``ValueError`` naming the file,
    the table and the key of a bad entry.  ``path`` may name a built-in config (``"paper"``)."""
    d = read_toml(path)
    try:
        config_from_dict(d)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return d
