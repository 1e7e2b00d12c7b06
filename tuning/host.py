"""What `eha` sets on the host before JAX starts: every CPU core a JAX device, and 512-bit
vectors where the CPU has AVX-512 (``XLA_FLAGS``)."""

from __future__ import annotations

import os

__all__ = ["xla_flags", "use_host_cores"]


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read()
    except OSError:
        return False


def xla_flags(flags: str = "") -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with what :func:`use_host_cores` adds to it."""
    if "xla_force_host_platform_device_count" not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        flags = f"{flags} --xla_force_host_platform_device_count={n}"
    if "xla_cpu_prefer_vector_width" not in flags and _has_avx512():
        flags = f"{flags} --xla_cpu_prefer_vector_width=512"
    return flags.strip()


def use_host_cores() -> None:
    """Expose every CPU core as a JAX device (before JAX starts), so batches can be sharded, and
    on a CPU with AVX-512 let XLA use 512-bit vectors (``--xla_cpu_prefer_vector_width=512``:
    its default is 256; on this project's CI machine, an Intel Xeon, the paper plant's loop ran
    1.1-1.2x faster with it in an A/B run, the physical plant 1.6x in one run; on an AMD EPYC
    (Zen 4) the bench's default forward 5.58 against 6.59 ns per trajectory-step).

    Respects a device count or vector width the user already put in ``XLA_FLAGS``; has no
    effect once JAX has initialised its backend (as inside the test process).
    """
    os.environ["XLA_FLAGS"] = xla_flags(os.environ.get("XLA_FLAGS", ""))
