"""C99 export of one gain-table row: the control law (24) and a sampled controller around it.

``eha export gains.json --format c --row N --out DIR`` writes ``ehajax_controller.h`` and
``ehajax_controller.c``: no dynamic memory, nothing beyond ``<math.h>``, the row's gains, law and
boundary layer, the current limit, the sample period, the computation delay and the controller's
model constants (a21, a22, b̄2, α, β, γ, Ps, Ka, τ) written as literals.  The C follows
:func:`ehajax.control` term by term, with the paper's typos corrected as there (see
``ehajax/controller.py``), in the same order of operations, so in double precision it agrees
with the simulator's law to rounding.  :mod:`tuning.ccheck` compiles it and checks that.

Entry points::

    double ehajax_u(const double x[4], double z0, const double ref[4], double *s);
    void   ehajax_init(ehajax_ctrl *c);
    double ehajax_step(ehajax_ctrl *c, const double x[4], const double ref[4]);

``ehajax_step`` is one controller sample: it advances z0 of (17) by the trapezoid rule over the
measured samples of e = x1 − r, evaluates (24) and returns the command of ``delay`` samples ago
(the first command fills the delay line, as the simulator holds its t = 0 command).  The
simulator instead integrates z0' = x1 − r with the plant's RK4 between samples, which a
controller that only sees samples cannot do; the trapezoid differs from it by O(Ts²·ë).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import ehajax as eh
from tuning.table import gains_from_row

__all__ = ["CSpec", "PRECISIONS", "FILES", "spec_from_table", "render", "write"]

PRECISIONS = ("double", "float")
FILES = ("ehajax_controller.h", "ehajax_controller.c")


@dataclasses.dataclass(frozen=True)
class CSpec:
    """What one export bakes in.

    Attributes:
        gains: the row's gains and law.
        model: the controller's model of the plant (its a21, a22, b̄2, α, β, γ, Ps, Ka, τ).
        rate_hz: controller sample rate [Hz].
        delay: computation delay [samples], >= 0.
        u_max: current limit [A], or ``None`` for none.
        precision: ``"double"`` or ``"float"``: the arithmetic of the law (the API is double).
        source: one line saying where the gains came from (written in the header).
    """

    gains: eh.Gains
    model: eh.PlantParams = eh.PlantParams()
    rate_hz: float = 10_000.0
    delay: int = 0
    u_max: float | None = 0.01
    precision: str = "double"
    source: str = ""

    def __post_init__(self):
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"sample rate must be a finite number > 0 [Hz], got {self.rate_hz!r}")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"delay must be an integer >= 0 [samples], got {self.delay!r}")
        if self.u_max is not None and not (math.isfinite(self.u_max) and self.u_max > 0):
            raise ValueError(f"u_max must be > 0 [A] or None, got {self.u_max!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")

    def replace(self, **changes) -> "CSpec":
        return dataclasses.replace(self, **changes)


def _describe_rows(rows) -> str:
    def one(i, r):
        budget = (r.get("condition") or {}).get("chattering_budget")
        held = ((r.get("metrics") or {}).get("heldout") or {}).get("rms_mean")
        return (f"  row {i}: {r['switch']}" + (f", budget {budget} A/s" if budget is not None else "")
                + (f", held-out {held * 1e3:.3f} mm" if isinstance(held, (int, float)) else ""))

    return "\n".join(one(i, r) for i, r in enumerate(rows))


def spec_from_table(table: dict, row: int | None = None, *, rate_hz: float | None = None,
                    delay: int | None = None, u_max: float | None | str = "table",
                    precision: str = "double", name: str = "gains.json") -> CSpec:
    """The :class:`CSpec` of row ``row`` of a loaded gain table.

    The model constants, sample rate, delay and current limit default to the ones the table was
    validated with (its provenance: ``plant``, ``heldout.control_rate_hz``,
    ``heldout.delay_samples``, ``u_max``); give them to override.  ``row`` may be left out only
    for a one-row table; otherwise ``ValueError`` lists the rows.
    """
    rows = table["rows"]
    if row is None:
        if len(rows) != 1:
            raise ValueError(f"{name} has {len(rows)} rows; choose one with --row N:\n{_describe_rows(rows)}")
        row = 0
    if not 0 <= row < len(rows):
        raise ValueError(f"row {row} out of range: {name} has {len(rows)} rows")
    prov = table.get("provenance") or {}
    held = prov.get("heldout") or {}
    model = eh.PlantParams(**{k: float(v) for k, v in (prov.get("plant") or {}).items()})
    rate = rate_hz if rate_hz is not None else float(held.get("control_rate_hz", 10_000.0))
    lag = delay if delay is not None else int(held.get("delay_samples", 0))
    limit = prov.get("u_max", 0.01) if u_max == "table" else u_max
    commit = prov.get("git_commit") or "?"
    source = f"{name} row {row} (ehajax {prov.get('version', '?')}, commit {commit[:12]}, {prov.get('date', '?')})"
    return CSpec(gains=gains_from_row(rows[row]), model=model, rate_hz=float(rate), delay=lag,
                 u_max=None if limit is None else float(limit), precision=precision, source=source)


def _lit(v: float) -> str:
    """A C double literal that reads back to exactly ``v``."""
    text = repr(float(v))
    return text if any(c in text for c in ".en") else text + ".0"


_HEADER = """\
/* ehajax_controller.h: block-control + sliding-mode + integral controller of an
 * electro-hydraulic actuator, eqs (13)-(24) (paper's typos corrected as in ehajax).
 * Generated by `eha export --format c` from {source}.
 * Do not edit by hand: regenerate from the gain table.
 *
 * Law {law}{law_detail}; arithmetic in {precision}.
 * Units SI.  x = (x1 piston position [m], x2 piston velocity [m/s],
 *                 x3 load pressure P1 - P2 [Pa], x4 spool position [m]);
 *          ref = (r [m], dr/dt [m/s], d2r/dt2 [m/s^2], d3r/dt3 [m/s^3]).
 */
#ifndef EHAJAX_CONTROLLER_H
#define EHAJAX_CONTROLLER_H

#ifdef __cplusplus
extern "C" {{
#endif

#define EHAJAX_LAW "{law}"
#define EHAJAX_TS {ts}  /* controller sample period [s] ({rate:g} Hz) */
#define EHAJAX_DELAY {delay}  /* computation delay [samples]: a command is applied {delay} sample(s) later */
{umax_line}

/* State of ehajax_step.  Allocate it anywhere (static, stack); touch it only through
 * ehajax_init and ehajax_step. */
struct ehajax_ctrl {{
    double z0;           /* integral of the measured error x1 - r [m s], eq (17) */
    double e_prev;       /* x1 - r at the previous sample [m] */
    double line[{line}];  /* delay line of commands [A] */
    int head;            /* the next slot of line */
    int started;         /* 0 until the first ehajax_step after ehajax_init */
}};
typedef struct ehajax_ctrl ehajax_ctrl;
#define EHAJAX_CTRL_SIZE sizeof(ehajax_ctrl)

/* Law (24) at one sample: the current [A], clipped to +-EHAJAX_U_MAX where there is a limit.
 * z0 [m s] is the integral of x1 - r; s (may be NULL) receives the sliding variable z4 [m/s^3]. */
double ehajax_u(const double x[4], double z0, const double ref[4], double *s);

/* Reset: z0 = 0, empty delay line. */
void ehajax_init(ehajax_ctrl *c);

/* One sample, called every EHAJAX_TS: z0 += Ts/2 (e_prev + e) (trapezoid rule; nothing on the
 * first call), u = ehajax_u(x, z0, ref), and returns the command computed EHAJAX_DELAY samples
 * ago (the first command fills the delay line). */
double ehajax_step(ehajax_ctrl *c, const double x[4], const double ref[4]);

#ifdef __cplusplus
}}
#endif

#endif /* EHAJAX_CONTROLLER_H */
"""

_SOURCE = """\
/* ehajax_controller.c: generated by `eha export --format c` from {source}.
 * Every term follows ehajax/controller.py (the paper's eqs (13)-(24), corrected); the names in
 * the comments are the paper's. */
#include <math.h>
#include <stddef.h>

#include "ehajax_controller.h"

typedef {real} ehajax_real;
#define R(v) ((ehajax_real)(v))

/* Gains, eqs (18), (20), (24). */
#define K0 R({k0})  /* [1/s^3] */
#define K1 R({k1})  /* [1/s^2] */
#define K2 R({k2})  /* [1/s] */
#define K3 R({k3})  /* [1/s] */
#define K4 R({k4})  /* [m/s^4] */
{phi_line}
{branch_line}

/* The controller's model of the plant, eqs (6), (16), (23). */
#define A21 R({a21})  /* ks/m [1/s^2] */
#define A22 R({a22})  /* bd/m [1/s] */
#define B2 R({b2})  /* area/m [m^2/kg] */
#define ALPHA R({alpha})  /* [N/m^3] */
#define BETA R({beta})  /* [1/s] */
#define GAMMA R({gamma})  /* [kg^0.5/(m^1.5 s^2)] */
#define PS R({Ps})  /* supply pressure [Pa] */
#define KA R({Ka})  /* servovalve gain [m/A] */
#define TAU R({tau})  /* servovalve time constant [s] */
#define RADICAND_MIN R({rad_min})  /* 1e-6 Ps: keeps the square roots real at x3 = +-Ps */

static ehajax_real sgn(ehajax_real v) {{ return v > 0 ? R(1) : (v < 0 ? R(-1) : R(0)); }}

static ehajax_real root(ehajax_real rad) {{ return {sqrt}(rad > RADICAND_MIN ? rad : RADICAND_MIN); }}

double ehajax_u(const double x[4], double z0_in, const double ref[4], double *s_out)
{{
    const ehajax_real x1 = R(x[0]), x2 = R(x[1]), x3 = R(x[2]), x4 = R(x[3]);
    const ehajax_real r = R(ref[0]), r1 = R(ref[1]), r2 = R(ref[2]), r3 = R(ref[3]);
    const ehajax_real z0 = R(z0_in);
    const ehajax_real z1 = x1 - r;                                            /* (13) */
    const ehajax_real z2 = x2 - r1;                                           /* (14) */
    const ehajax_real d2 = -A21 * r - A22 * r1 - r2;                          /* (16) */
    const ehajax_real z3 = B2 * x3 + K0 * z0 + K1 * z1 + K2 * z2 + d2;        /* (18) */
    /* f3 of (19); the paper prints beta*k0 for c0 and drops -k2*k0 */
    const ehajax_real c0 = (BETA - K2) * K0;
    const ehajax_real c1 = K0 + BETA * K1 - K2 * (A21 + K1);
    const ehajax_real c2 = K1 + BETA * K2 - B2 * ALPHA - K2 * (A22 + K2);
    const ehajax_real c3 = K2 - BETA;
    const ehajax_real f3 = c0 * z0 + c1 * z1 + c2 * z2 + c3 * z3;
    /* d3 of (19); the paper prints r'' for the last term, it is r''' */
    const ehajax_real d3 = -A21 * BETA * r - (B2 * ALPHA + A22 * BETA + A21) * r1 - (BETA + A22) * r2 - r3;
    const ehajax_real b3 = B2 * GAMMA * root(PS - sgn(x4) * x3);              /* (19), branch of (22) */
    const ehajax_real z4 = f3 + K3 * z3 + d3 + b3 * x4;                       /* (21): s = z4 */
    const ehajax_real b4 = GAMMA * B2 * (KA / TAU) * root({b4_radicand});  /* (23) */
    double u = (double)(-K4 / b4 * ({switch}));                               /* (24) */
    if (s_out != NULL) *s_out = (double)z4;
{clip}    return u;
}}

void ehajax_init(ehajax_ctrl *c)
{{
    int i;
    c->z0 = 0.0;
    c->e_prev = 0.0;
    for (i = 0; i < {line}; ++i) c->line[i] = 0.0;
    c->head = 0;
    c->started = 0;
}}

double ehajax_step(ehajax_ctrl *c, const double x[4], const double ref[4])
{{
    const double e = x[0] - ref[0];
    double u;
    if (c->started) c->z0 += 0.5 * EHAJAX_TS * (c->e_prev + e);  /* (17), trapezoid rule */
    c->e_prev = e;
    u = ehajax_u(x, c->z0, ref, NULL);
{delay_code}    c->started = 1;
    return u;
}}
"""

_DELAY = """\
    {
        int i;
        double out;
        if (!c->started) for (i = 0; i < EHAJAX_DELAY; ++i) c->line[i] = u;
        out = c->line[c->head];
        c->line[c->head] = u;
        c->head = (c->head + 1) % EHAJAX_DELAY;
        u = out;
    }
"""


def render(spec: CSpec) -> dict[str, str]:
    """The two files of the export, ``{file name: text}``."""
    g, p = spec.gains, spec.model
    f = spec.precision == "float"
    sqrt, tanh = ("sqrtf", "tanhf") if f else ("sqrt", "tanh")
    law = g.switch
    smooth = law in ("tanh", "sat")
    if law == "sign":
        sw = "sgn(z4)"
    elif law == "tanh":
        sw = f"{tanh}(z4 / PHI)"
    else:
        sw = "z4 / PHI > R(1) ? R(1) : (z4 / PHI < R(-1) ? R(-1) : z4 / PHI)"
    branch = float(g.branch)
    b4_rad = f"PS - {tanh}(x4 / BRANCH) * x3" if branch else "PS - sgn(x4) * x3"
    detail = (f", phi = {float(g.phi):g} m/s^3" if smooth else "")
    detail += (f", spool branch blended over {branch:g} m" if branch else ", branch of (23) by sgn(x4)")
    line = max(spec.delay, 1)
    ts = 1.0 / spec.rate_hz
    if spec.u_max is None:
        umax_line = "/* no current limit */"
        clip = ""
    else:
        umax_line = f"#define EHAJAX_U_MAX {_lit(spec.u_max)}  /* current limit [A] */"
        clip = "    if (u > EHAJAX_U_MAX) u = EHAJAX_U_MAX;\n    if (u < -EHAJAX_U_MAX) u = -EHAJAX_U_MAX;\n"
    header = _HEADER.format(source=spec.source or "a gain table", law=law, law_detail=detail,
                            precision=spec.precision, ts=_lit(ts), rate=spec.rate_hz, delay=spec.delay,
                            umax_line=umax_line, line=line)
    source = _SOURCE.format(
        source=spec.source or "a gain table", real=spec.precision,
        k0=_lit(g.k0), k1=_lit(g.k1), k2=_lit(g.k2), k3=_lit(g.k3), k4=_lit(g.k4),
        phi_line=f"#define PHI R({_lit(g.phi)})  /* boundary layer [m/s^3] */" if smooth else "",
        branch_line=f"#define BRANCH R({_lit(branch)})  /* spool width of the branch blend [m] */" if branch else "",
        a21=_lit(p.a21), a22=_lit(p.a22), b2=_lit(p.b2), alpha=_lit(p.alpha), beta=_lit(p.beta),
        gamma=_lit(p.gamma), Ps=_lit(p.Ps), Ka=_lit(p.Ka), tau=_lit(p.tau),
        rad_min=_lit(eh.RADICAND_FLOOR * p.Ps), sqrt=sqrt, b4_radicand=b4_rad, switch=sw, clip=clip,
        line=line, delay_code=_DELAY if spec.delay else "")
    return {FILES[0]: header, FILES[1]: source}


def write(spec: CSpec, out: Path) -> list[Path]:
    """Write the export into folder ``out`` (created); returns the paths written."""
    from tuning.io import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in render(spec).items():
        atomic_write_text(out / name, text)
        paths.append(out / name)
    return paths
