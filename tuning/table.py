"""Gain tables: ``gains.json`` (schema ``ehajax.gains/1``), ``gains.csv``, and exports.

JSON: ``{"schema": "ehajax.gains/1", "provenance": {...}, "rows": [row, ...]}``; each row has
``k0..k4``, ``phi``, ``switch``, ``eigenvalues`` (list; a complex one as [re, im]),
``condition`` (e.g. ``{"M": [0, 600], "chattering_budget": 0.5}``; null budget = the sign row)
and ``metrics`` (``train``, ``heldout`` with the row's own law).  ``export`` writes csv, toml or
a C header.
"""

from __future__ import annotations

import csv
import io
import json
import re

import numpy as np

import ehajax as eh

__all__ = ["SCHEMA", "GAIN_KEYS", "eigs_json", "gains_json", "row_from_gains", "gains_from_row", "load", "load_row",
           "dumps_json", "to_csv", "to_toml", "to_c_header", "export", "FORMATS"]

SCHEMA = "ehajax.gains/1"
GAIN_KEYS = ("k0", "k1", "k2", "k3", "k4", "phi")
FORMATS = ("csv", "toml", "c-header")


def eigs_json(ev) -> list:
    """Eigenvalues as JSON: floats, or [re, im] pairs when any is complex."""
    ev = np.asarray(ev)
    return [float(v) if np.isrealobj(ev) else [float(v.real), float(v.imag)] for v in ev]


def gains_json(g: eh.Gains) -> dict:
    """k0..k4, phi, switch and branch of ``g`` as plain JSON values."""
    return {**{k: float(getattr(g, k)) for k in GAIN_KEYS}, "switch": g.switch, "branch": float(g.branch)}


def row_from_gains(g: eh.Gains, condition: dict, metrics: dict, plant=eh.PlantParams(), **extra) -> dict:
    return {**gains_json(g), "eigenvalues": eigs_json(eh.eigenvalues(g, plant)), "condition": condition,
            "metrics": metrics, **extra}


def _number(row: dict, key: str, default=None) -> float:
    v = row.get(key, default) if default is not None else row[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise ValueError(f"{key} must be a number, got {v!r}")
    try:
        return float(v)
    except ValueError:
        raise ValueError(f"{key} must be a number, got {v!r}") from None


def gains_from_row(row: dict, switch: str | None = None) -> eh.Gains:
    """:class:`ehajax.Gains` of a table row (``switch`` overrides the row's law); a bad or
    missing value raises ``ValueError`` naming its key."""
    try:
        return eh.Gains(**{k: _number(row, k) for k in GAIN_KEYS}, switch=switch or row["switch"],
                        branch=_number(row, "branch", 0.0))
    except KeyError as e:
        raise ValueError(f"gain table row lacks {e.args[0]!r}") from None


def load(path) -> dict:
    """Read and check a gains.json file."""
    try:
        with open(path) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise ValueError(f"{path}: not a gain table (schema must be {SCHEMA!r})")
    if not isinstance(d.get("rows"), list) or not d["rows"]:
        raise ValueError(f"{path}: no rows")
    for i, r in enumerate(d["rows"]):
        try:
            gains_from_row(r)  # validates
        except ValueError as e:
            raise ValueError(f"{path}: row {i}: {e}") from None
    return d


def load_row(path, i: int) -> dict:
    """Row ``i`` of the gain table at ``path`` (``ValueError`` if the file or index is bad)."""
    rows = load(path)["rows"]
    if not 0 <= i < len(rows):
        raise ValueError(f"row {i} out of range: {path} has {len(rows)} rows")
    return rows[i]


def dumps_json(provenance: dict, rows: list) -> str:
    return json.dumps({"schema": SCHEMA, "provenance": provenance, "rows": rows}, indent=2) + "\n"


def _flat(row: dict) -> dict:
    out = {"row": row.get("row", "")}
    out.update({k: repr(float(row[k])) for k in GAIN_KEYS})
    out["switch"] = row["switch"]
    out["branch"] = repr(float(row.get("branch", 0.0)))
    out["eigenvalues"] = json.dumps(row["eigenvalues"])
    out["condition"] = json.dumps(row["condition"])
    for split, m in row.get("metrics", {}).items():
        for k in ("rms_mean", "rms_p95", "rms_max", "n_diverged", "u_tv_per_s_mean"):
            if k in m:
                out[f"{split}_{k}"] = m[k]
    return out


def to_csv(table: dict) -> str:
    rows = [_flat({**r, "row": i}) for i, r in enumerate(table["rows"])]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if v is None:
        return '"none"'
    raise ValueError(f"cannot write {type(v).__name__} to TOML")


def to_toml(table: dict) -> str:
    lines = [f"schema = {json.dumps(SCHEMA)}", "", "[provenance]"]
    lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in table["provenance"].items()]
    for r in table["rows"]:
        lines += ["", "[[rows]]"]
        lines += [f"{k} = {_toml_value(float(r[k]))}" for k in GAIN_KEYS]
        lines += [f"switch = {json.dumps(r['switch'])}", f"branch = {_toml_value(float(r.get('branch', 0.0)))}",
                  f"eigenvalues = {_toml_value(r['eigenvalues'])}",
                  f"condition = {_toml_value(r['condition'])}"]
    return "\n".join(lines) + "\n"


def _c_ident(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", s).upper()


def to_c_header(table: dict, name: str = "eha_gains") -> str:
    prov = table["provenance"]
    guard = _c_ident(name) + "_H"
    n = len(table["rows"])
    lines = [
        f"/* {SCHEMA} gain table, generated by eha export. Do not edit by hand. */",
        f"/* ehajax {prov.get('version', '?')}, commit {prov.get('git_commit', '?')}, {prov.get('date', '?')} */",
        f"#ifndef {guard}", f"#define {guard}", "",
        f"#define {_c_ident(name)}_ROWS {n}",
        "",
        "/* switch: 0 = sign, 1 = tanh, 2 = sat. u = -k4 / b4 * switch(s / phi) [A]. */",
        "/* branch [m]: 0 = b4 by sgn(x4) (eq 23); > 0 = sqrt(Ps - tanh(x4 / branch) * x3) in b4. */",
        "typedef struct {",
        "    double k0, k1, k2, k3, k4, phi;",
        "    int switch_law;",
        "    double branch;",
        "    double M_lo, M_hi; /* condition: disturbance range [N] this row was tuned for */",
        f"}} {name}_row;", "",
        f"static const {name}_row {name}[{_c_ident(name)}_ROWS] = {{",
    ]
    law = {"sign": 0, "tanh": 1, "sat": 2}
    for r in table["rows"]:
        lo, hi = (r.get("condition", {}).get("M") or [0.0, 0.0])[:2]
        ks = ", ".join(f"{float(r[k]):.17g}" for k in GAIN_KEYS)
        lines.append(f"    {{{ks}, {law[r['switch']]}, {float(r.get('branch', 0.0)):.17g}, {float(lo):.17g}, "
                     f"{float(hi):.17g}}},")
    lines += ["};", "", f"#endif /* {guard} */", ""]
    return "\n".join(lines)


def export(table: dict, fmt: str) -> str:
    if fmt == "csv":
        return to_csv(table)
    if fmt == "toml":
        return to_toml(table)
    if fmt == "c-header":
        return to_c_header(table)
    raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
