"""Where perfcap finds the shared data: one setting, ``PERFCAP_SHARED``, default ``../shared``.

``../shared`` is taken relative to the repository root (the folder holding ``pyproject.toml``), so
commands work from any working directory of a checkout.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from perfcap.errors import PerfcapError, no_such

REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_dir() -> Path:
    """The shared data folder: ``$PERFCAP_SHARED`` or ``<repo>/../shared``."""
    env = os.environ.get("PERFCAP_SHARED")
    return Path(env) if env else (REPO_ROOT.parent / "shared")


def shared_path(*parts: str, must_exist: bool = True) -> Path:
    """A path under the shared folder; a clear error when it is missing."""
    p = shared_dir().joinpath(*parts)
    if must_exist and not p.exists():
        raise no_such(p, "file or folder", "shared data: set PERFCAP_SHARED to the folder holding data/, "
                                           "default ../shared")
    return p


@functools.lru_cache(maxsize=1)
def _cpu_info() -> str:
    """``/proc/cpuinfo`` (read once: every solve and eye reader asks for the precision)."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def bf16_units(info: str | None = None) -> str:
    """The bfloat16 matrix units this CPU has, from its flags: ``"AMX"`` (``amx_bf16``), ``"AVX-512
    BF16"`` (``avx512_bf16``) or ``"no bf16 units"``."""
    flags = set(next((ln.split(":", 1)[1].split() for ln in (info if info is not None else _cpu_info()).splitlines()
                      if ln.startswith("flags")), []))
    return "AMX" if "amx_bf16" in flags else "AVX-512 BF16" if "avx512_bf16" in flags else "no bf16 units"


def cpu_name() -> str:
    """The CPU's model name and its bfloat16 units (:func:`bf16_units`), from ``/proc/cpuinfo``: every
    printed speed figure names it."""
    import platform

    info = _cpu_info()
    name = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")),
                platform.processor() or platform.machine())
    return f"{name} ({bf16_units(info)})"


def cpu_has_fast_bf16() -> bool:
    """Whether bfloat16 matrix products run fast on this CPU: where it has bf16 units, AMX tiles or AVX-512
    BF16 (oneDNN runs bf16 on them natively); without either, bf16 is emulated. Measured, one thread: on a
    Xeon with AMX a 2,048-wide MLP ran 3x faster under bf16 autocast; on an AMD EPYC with AVX-512 BF16,
    matrix products of 512 to 2,048 ran at 0.33-0.38 TFLOP/s against 0.05-0.09 for fp32 (the MLP 12.9 ms
    against 58.1); on a Xeon with AVX-512 alone, 0.03 against 0.15.
    ``PERFCAP_PRECISION=bf16|fp32`` overrides (:func:`precision_override`)."""
    env = precision_override()
    return bf16_units() != "no bf16 units" if env is None else env == "bf16"


def precision_override() -> str | None:
    """``PERFCAP_PRECISION``: ``"bf16"``, ``"fp32"``, or ``None`` for ``auto`` or unset (the CPU's flags
    decide); any other value is a user error."""
    env = os.environ.get("PERFCAP_PRECISION", "").strip().lower()
    if env in ("", "auto"):
        return None
    if env not in ("bf16", "fp32"):
        raise PerfcapError(f"PERFCAP_PRECISION must be bf16, fp32 or auto (got {env[:20]!r})")
    return env


def precision_name(bf16: bool) -> str:
    return "bf16" if bf16 else "fp32"


def keep_freed_memory(trim_mb: int = 1024, top_pad_mb: int = 64) -> bool:
    """Let glibc's malloc keep freed memory for the next allocation instead of handing it back to the
    system (``mallopt``: no ``mmap`` for blocks under ``trim_mb``, the heap trimmed only above it).

    A solve allocates and frees the same tens of megabytes of tensors per network batch and marker-fit
    block; by default each large block is a fresh ``mmap`` whose pages fault in again on first touch.
    Measured on the 1-minute 120 Hz take of ``benchmarks/body_day.py`` (``perfcap body solve``, AMD EPYC
    with AVX2 only, 2 threads, fp32, ``farm-bench -n 6`` paired with the code before): system time 1.16 ->
    0.53 s, wall 0.91x, peak memory 568 -> 643 MB; the same BVH. Returns False (and changes nothing)
    where the C library is not glibc. Called by the commands that run a network over a long input (the body
    solves, ``perfcap speech animate``); not by training, whose hours of allocations are better returned."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3  # <malloc.h>
    big = trim_mb << 20
    return bool(mallopt(m_mmap_threshold, big) and mallopt(m_trim_threshold, big)
                and mallopt(m_top_pad, top_pad_mb << 20))
