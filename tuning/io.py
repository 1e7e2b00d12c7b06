"""Atomic file output: a file appears whole or not at all."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_savefig", "check_writable"]


def check_writable(path) -> Path:
    """``path`` as a Path whose parent folder exists (``ValueError`` otherwise)."""
    p = Path(path)
    if not p.parent.is_dir():
        raise ValueError(f"folder does not exist for output file: {p}")
    if p.is_dir():
        raise ValueError(f"output path is a folder: {p}")
    return p


def atomic_write_text(path, text: str) -> None:
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def atomic_savefig(fig, path, **kw) -> None:
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.stem}.", suffix=p.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, **kw)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
