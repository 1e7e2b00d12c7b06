"""Uncertainty spec (TOML) → seeded samples of plant, friction, disturbance and sensor values.

A spec file (the default is built in: ``ehajax/configs/uncertainty.toml``, by name ``uncertainty``)::

    [sampling]    method = "lhs" | "random"
    [reference]   segments = 3 (Chen segments per sample, axes x, y, z in turn), length = 1.0 [s]
    [digital]     rate_hz, delay (controller samples), u_max [A] (or false), dt [s], friction,
                  plant ("paper" or "physical": the plant model the samples run on)
    [failure]     rms_mm: a sample fails if it diverges or its RMS error exceeds this
    [plant]       m, ks, bd, alpha, beta, gamma, Ps, an, bn, cn, M, and bulk: the effective bulk
                  modulus over the volume, βe/Vt, relative to the paper's (nominal 1), a factor on
                  α, β and γ together (all three are ∝ βe/Vt, eq 6)
    [friction]    Fc, Fs, vs
    [disturbance] step [N], step_time [s], sine [N], freq [Hz], phase [rad]
    [noise]       x1 [m], x2 [m/s], x3 [Pa], x4 [m]: standard deviation per controller sample

Each entry of the last four tables is a number (fixed) or a distribution::

    { dist = "uniform",   rel = 0.2 }              nominal·(1 + U(−0.2, 0.2))
    { dist = "uniform",   low = 0, high = 600 }
    { dist = "normal",    rel = 0.05 }             nominal·(1 + 0.05·N(0, 1))
    { dist = "normal",    mean = 1e7, sd = 2e5 }
    { dist = "lognormal", rel = 0.2 }              nominal·exp(0.2·N(0, 1))  (median = nominal)
    { dist = "lognormal", median = 2.0, sigma = 0.5 }

``rel`` needs a nominal value: the paper's plant table and this project's friction defaults;
disturbance and noise have none.  Only the plant is perturbed: the controller keeps the
nominal model it was designed with.  Unknown tables, keys or distributions raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import statistics

import numpy as np

import ehajax as eh

__all__ = ["Quantity", "Digital", "UncertaintySpec", "load_spec", "spec_from_dict", "unit_samples", "scenario_fields",
           "METHODS"]

METHODS = ("lhs", "random")
DISTS = ("uniform", "normal", "lognormal")
_NOMINAL = {
    "plant": {**{k: getattr(eh.PlantParams(), k) for k in ("m", "ks", "bd", "alpha", "beta", "gamma", "Ps", "an", "bn", "cn",
                                                             "M")}, "bulk": 1.0},
    "friction": {k: getattr(eh.FrictionParams(), k) for k in ("Fc", "Fs", "vs")},
    "disturbance": dict.fromkeys(("step", "step_time", "sine", "freq", "phase")),
    "noise": dict.fromkeys(("x1", "x2", "x3", "x4")),
}
_DEFAULT = {"disturbance": {"step": 0.0, "step_time": 0.0, "sine": 0.0, "freq": 1.0, "phase": 0.0},
            "noise": dict.fromkeys(("x1", "x2", "x3", "x4"), 0.0)}
# Domain of each value: (lower bound, strict?).  Anything else may take any finite value.
_DOMAIN = {**{f"plant.{k}": (0.0, True) for k in ("m", "alpha", "gamma", "Ps", "an", "bn", "cn", "bulk")},
           **{f"plant.{k}": (0.0, False) for k in ("ks", "bd", "beta")},
           "friction.Fc": (0.0, False), "friction.Fs": (0.0, False), "friction.vs": (0.0, True),
           "disturbance.step_time": (0.0, False), "disturbance.freq": (0.0, False),
           **{f"noise.{k}": (0.0, False) for k in ("x1", "x2", "x3", "x4")}}
_SECTIONS = {
    "sampling": ("method",),
    "reference": ("segments", "length"),
    "digital": ("rate_hz", "delay", "u_max", "dt", "friction", "plant"),
    "failure": ("rms_mm",),
    **{k: tuple(v) for k, v in _NOMINAL.items()},
}
_DIST_KEYS = {"uniform": (("rel",), ("low", "high")), "normal": (("rel",), ("mean", "sd")),
              "lognormal": (("rel",), ("median", "sigma"))}


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One value of the spec: fixed (``dist`` None, value ``a``) or a distribution.

    ``uniform``: a = low, b = high.  ``normal``: a = mean, b = sd.  ``lognormal``: a = log of
    the median, b = σ of the log.
    """

    name: str
    dist: str | None
    a: float
    b: float = 0.0

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF at ``u`` ∈ (0, 1), shape (n,) → values, shape (n,)."""
        if self.dist is None:
            return np.full(np.shape(u), self.a)
        if self.dist == "uniform":
            return self.a + (self.b - self.a) * u
        z = np.vectorize(statistics.NormalDist().inv_cdf, otypes=[float])(u)
        return self.a + self.b * z if self.dist == "normal" else np.exp(self.a + self.b * z)

    def describe(self) -> str:
        if self.dist is None:
            return f"{self.a:g}"
        if self.dist == "uniform":
            return f"U({self.a:g}, {self.b:g})"
        if self.dist == "normal":
            return f"N({self.a:g}, sd {self.b:g})"
        return f"lognormal(median {np.exp(self.a):g}, sigma {self.b:g})"


@dataclasses.dataclass(frozen=True)
class Digital:
    """The digital controller and the integration step (fixed for a whole sweep: compile-time)."""

    rate_hz: float = 10_000.0
    delay: int = 1
    u_max: float | None = 0.01
    dt: float = 1e-5
    friction: str = "hard"
    plant: str = "paper"

    def sim_config(self, T: float) -> eh.SimConfig:
        return eh.SimConfig(T=T, dt=self.dt, control_every=eh.SimConfig.control_every_for(self.rate_hz, self.dt),
                            friction=self.friction, u_max=self.u_max, delay=self.delay, plant=self.plant)


@dataclasses.dataclass(frozen=True)
class UncertaintySpec:
    """A parsed spec: every quantity (fixed ones too), sampling method, reference and controller."""

    quantities: tuple[Quantity, ...]
    method: str = "lhs"
    segments: int = 3
    length: float = 1.0
    digital: Digital = Digital()
    failure_rms_mm: float = 1.0
    source: str = ""  # canonical JSON of the parsed tables (identifies the spec in a resume)

    @property
    def uncertain(self) -> tuple[str, ...]:
        """Names of the quantities that vary, in spec order (the sampled dimensions)."""
        return tuple(q.name for q in self.quantities if q.dist is not None)

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.source.encode()).hexdigest()[:16]

    def value(self, name: str) -> Quantity:
        return next(q for q in self.quantities if q.name == name)

    def sample(self, n: int, seed: int, stream: tuple = ()) -> dict[str, np.ndarray]:
        """``n`` draws of every quantity (name → array (n,)), reproducible from ``seed``.

        ``stream`` (integers) picks another independent stream of the same seed: ``eha sweep``
        draws from ``()``, robust tuning from ``(stream id, step)`` (:mod:`tuning.robust`), so
        no training plant is ever a sweep sample.  Static friction below Coulomb friction in a
        draw is raised to it (Fs ≥ Fc).  A draw outside a value's domain (a negative mass, say)
        raises ``ValueError``.
        """
        if int(n) < 1:
            raise ValueError(f"need at least 1 sample, got {n}")
        u = unit_samples(int(n), len(self.uncertain), seed, self.method, stream)
        cols = dict(zip(self.uncertain, u.T))
        out = {q.name: q.ppf(cols[q.name]) if q.dist else np.full(int(n), q.a) for q in self.quantities}
        out["friction.Fs"] = np.maximum(out["friction.Fs"], out["friction.Fc"])
        for name, v in out.items():
            bound, strict = _DOMAIN.get(name, (-np.inf, False))
            bad = ~np.isfinite(v) | ((v <= bound) if strict else (v < bound))
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"sample {i}: {name} = {v[i]:g} is outside its domain ({'>' if strict else '>='} "
                                 f"{bound:g}); narrow its spread or use a lognormal")
        return out


def unit_samples(n: int, d: int, seed: int, method: str = "lhs", stream: tuple = ()) -> np.ndarray:
    """(n, d) points in (0, 1)^d: independent uniforms, or a Latin hypercube (each dimension's
    n equal strata hit exactly once, jittered inside the stratum).  ``stream``: extra integers
    of the seed sequence, for independent streams of one seed."""
    if method not in METHODS:
        raise ValueError(f"sampling method must be one of {METHODS}, got {method!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E, *map(int, stream)]))
    if method == "random":
        u = rng.random((n, d))
    else:
        strata = np.argsort(rng.random((d, n)), axis=1).T  # a random permutation per dimension
        u = (strata + rng.random((n, d))) / n
    return np.clip(u, 1e-12, 1 - 1e-12)  # the normal inverse CDF is infinite at 0 and 1


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _quantity(section: str, key: str, v) -> Quantity:
    name, where = f"{section}.{key}", f"[{section}] {key}"
    if not isinstance(v, dict):
        return Quantity(name, None, _number(where, v))
    d = dict(v)
    dist = d.pop("dist", None)
    if dist not in DISTS:
        raise ValueError(f"{where}: dist must be one of {DISTS}, got {dist!r}")
    forms = _DIST_KEYS[dist]
    form = next((f for f in forms if set(f) == set(d)), None)
    if form is None:
        raise ValueError(f"{where}: a {dist} needs " + " or ".join("{" + ", ".join(f) + "}" for f in forms)
                         + f", got {sorted(d)}")
    vals = [_number(f"{where} {k}", d[k]) for k in form]
    if form == ("rel",):
        nominal = _NOMINAL[section][key]
        if nominal is None:
            raise ValueError(f"{where}: rel needs a nominal value and {name} has none; give absolute values")
        r = vals[0]
        if r <= 0:
            raise ValueError(f"{where}: rel must be > 0, got {r}")
        if dist == "uniform":
            return Quantity(name, dist, nominal * (1 - r), nominal * (1 + r))
        if dist == "normal":
            return Quantity(name, dist, nominal, abs(nominal) * r)
        if nominal <= 0:
            raise ValueError(f"{where}: a lognormal needs a positive nominal value, {name} is {nominal}")
        return Quantity(name, dist, float(np.log(nominal)), r)
    a, b = vals
    if dist == "uniform" and not a < b:
        raise ValueError(f"{where}: low must be < high, got {a}, {b}")
    if dist != "uniform" and b <= 0:
        raise ValueError(f"{where}: {form[1]} must be > 0, got {b}")
    if dist == "lognormal":
        if a <= 0:
            raise ValueError(f"{where}: median must be > 0, got {a}")
        a = float(np.log(a))
    return Quantity(name, dist, a, b)


def spec_from_dict(d: dict) -> UncertaintySpec:
    """Build and check a spec from parsed TOML tables (``ValueError`` naming the bad entry)."""
    eh.check_tables(d, _SECTIONS, "uncertainty-spec")
    qs = []
    for section, nominal in _NOMINAL.items():
        table = d.get(section, {})
        for key in nominal:
            default = _DEFAULT.get(section, nominal)[key]
            qs.append(_quantity(section, key, table[key]) if key in table else Quantity(f"{section}.{key}", None, default))
    default, base = UncertaintySpec(()), Digital()  # every default lives in the dataclasses
    method = d.get("sampling", {}).get("method", default.method)
    if method not in METHODS:
        raise ValueError(f"[sampling] method must be one of {METHODS}, got {method!r}")
    ref = d.get("reference", {})
    segments = ref.get("segments", default.segments)
    if isinstance(segments, bool) or not isinstance(segments, int) or segments < 1:
        raise ValueError(f"[reference] segments must be an integer >= 1, got {segments!r}")
    length = _number("[reference] length", ref.get("length", default.length))
    dig = dict(d.get("digital", {}))
    u_max = dig.pop("u_max", base.u_max)
    if u_max is False:
        u_max = None
    elif u_max is not None:
        u_max = _number("[digital] u_max", u_max)
    delay = dig.pop("delay", base.delay)
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise ValueError(f"[digital] delay must be an integer >= 0 (controller samples), got {delay!r}")
    friction = dig.pop("friction", base.friction)
    if friction not in eh.FRICTION_MODES:
        raise ValueError(f"[digital] friction must be one of {eh.FRICTION_MODES}, got {friction!r}")
    plant = dig.pop("plant", base.plant)
    if plant not in eh.PLANTS:
        raise ValueError(f"[digital] plant must be one of {tuple(eh.PLANTS)}, got {plant!r}")
    digital = Digital(rate_hz=_number("[digital] rate_hz", dig.get("rate_hz", base.rate_hz)), delay=delay, u_max=u_max,
                      dt=_number("[digital] dt", dig.get("dt", base.dt)), friction=friction, plant=plant)
    digital.sim_config(length)  # checks the rate, dt and length fit together
    rms_mm = _number("[failure] rms_mm", d.get("failure", {}).get("rms_mm", default.failure_rms_mm))
    if rms_mm <= 0:
        raise ValueError(f"[failure] rms_mm must be > 0, got {rms_mm}")
    spec = UncertaintySpec(tuple(qs), method, segments, length, digital, rms_mm,
                           source=json.dumps(d, sort_keys=True))
    spec.sample(1, 0)  # a spec whose first draw is already outside a domain fails here, not mid-sweep
    return spec


def load_spec(path, **changes) -> UncertaintySpec:
    """Parse and check an uncertainty spec TOML file (a path, or ``"uncertainty"``: the built-in
    default); a bad entry raises ``ValueError`` naming the file, the table and the key.

    ``changes`` = ``{table: {key: value}}`` override entries of the file before it is checked.
    """
    d = eh.read_toml(path, "uncertainty spec")
    for table, entries in changes.items():
        d.setdefault(table, {}).update(entries)
    try:
        return spec_from_dict(d)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


_PLANT = tuple(k for k in _NOMINAL["plant"] if k != "bulk")
#: The coefficients of eq (6) proportional to βe/Vt, which ``plant.bulk`` scales.
BULK_SCALED = ("alpha", "beta", "gamma")


def scenario_fields(draws: dict, rows: np.ndarray, keys: np.ndarray, dtype=np.float32) -> dict:
    """``ehajax.Scenario`` fields for the draws ``rows`` (n,): ``plant``, ``friction``,
    ``disturbance`` and ``noise`` (each ``None`` when the spec fixes it at zero), and ``model``
    (the nominal plant the controller keeps).

    Args:
        keys: noise key data, shape (n, 2) uint32 (one independent stream per scenario).
    """
    col = lambda name: np.asarray(draws[name][rows], dtype)  # noqa: E731
    bulk = np.asarray(draws["plant.bulk"][rows], np.float64)
    plant = {k: np.asarray(draws[f"plant.{k}"][rows] * (bulk if k in BULK_SCALED else 1.0), dtype) for k in _PLANT}
    disturbance = None
    if any(np.any(draws[f"disturbance.{k}"] != 0) for k in ("step", "sine")):
        disturbance = eh.Disturbance(**{k: col(f"disturbance.{k}") for k in _NOMINAL["disturbance"]})
    noise = None
    sigma = np.stack([draws[f"noise.x{i}"] for i in range(1, 5)], -1)
    if np.any(sigma != 0):
        noise = eh.MeasurementNoise(sigma=np.asarray(sigma[rows], dtype), key=np.asarray(keys, np.uint32))
    return {"plant": eh.PlantParams(**plant),
            "friction": eh.FrictionParams(Fc=col("friction.Fc"), Fs=col("friction.Fs"), vs=col("friction.vs")),
            "model": eh.PlantParams(), "disturbance": disturbance, "noise": noise}
