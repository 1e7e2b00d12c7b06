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
"""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np

from .gains import PAPER_EIGS, Gains, place
from .loop import SimConfig
from .params import FrictionParams, PlantParams
from .physical import HydraulicParams, derived
from .reference import AXES, PAPER_CHEN_START, ChenParams

__all__ = ["Setup", "load_config", "config_from_dict", "check_tables", "read_toml", "PRECISIONS"]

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


def _float(section, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"[{section}] {key} must be a number, got {v!r}")
    return float(v)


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

    plant = PlantParams(**{k: _float("plant", k, v) for k, v in get("plant").items()})
    friction = FrictionParams(**{k: _float("friction", k, v) for k, v in get("friction").items()})
    hydraulics = HydraulicParams(**{k: _float("hydraulics", k, v) for k, v in get("hydraulics").items()})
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
    chen = ChenParams(**{k: _float("reference", k, v) for k, v in ref.items()})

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
        gains = place(eigs, plant, switch=switch, **extra)
    else:
        ks = {k: _float("controller", k, c.pop(k)) for k in ("k0", "k1", "k2") if k in c}
        gains = Gains(switch=switch, **ks, **extra)

    s = dict(get("sim"))
    dt = _float("sim", "dt", s.pop("dt", 1e-5))
    precision = s.pop("precision", "f32")
    if precision not in PRECISIONS:
        raise ValueError(f"[sim] precision must be f32 or f64, got {precision!r}")
    if "control_rate" in s:
        s["control_every"] = SimConfig.control_every_for(_float("sim", "control_rate", s.pop("control_rate")), dt)
    if "u_max" in s:
        s["u_max"] = _float("sim", "u_max", s["u_max"])
    if "T" in s:
        s["T"] = _float("sim", "T", s["T"])
    sim = SimConfig(dt=dt, dtype=PRECISIONS[precision], **s)
    if sim.plant == "physical":
        derived(plant, hydraulics)  # the stroke must fit the chambers: say so now, not in a trace
    return Setup(plant, friction, chen, gains, sim, AXES[axis_name], start, hydraulics)


def read_toml(path, what: str = "config file") -> dict:
    """Parse a TOML file into nested tables (``ValueError`` with the file name on bad TOML)."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{what} not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"invalid TOML in {path}: {e}") from None


def load_config(path) -> dict:
    """Parse a config TOML file into nested tables (``ValueError`` with the file name on bad TOML)."""
    return read_toml(path)
