"""Atomic file output: a file appears whole or not at all."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_savefig", "atomic_save_npz", "check_writable"]


def check_writable(path) -> Path:
    """``path`` as a Path whose parent folder exists (``ValueError`` otherwise)."""
    p = Path(path)
    if not p.parent.is_dir():
        raise ValueError(f"folder does not exist for output file: {p}")
    if p.is_dir():
        raise ValueError(f"output path is a folder: {p}")
    return p


def atomic_write_text(path, text: str) -> None:
    _atomic(path, lambda tmp: Path(tmp).write_text(text))


def atomic_write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _atomic(path, write) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.stem}.", suffix=p.suffix)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_savefig(fig, path, **kw) -> None:
    _atomic(path, lambda tmp: fig.savefig(tmp, **kw))


def atomic_save_npz(path, arrays: dict) -> None:
    """``numpy.savez`` of ``arrays`` that appears whole or not at all (a killed run leaves no half chunk)."""

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    _atomic(path, write)
