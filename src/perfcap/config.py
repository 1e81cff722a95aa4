"""Where perfcap finds the shared data: one setting, ``PERFCAP_SHARED``, default ``../shared``.

``../shared`` is taken relative to the repository root (the folder holding ``pyproject.toml``), so
commands work from any working directory of a checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

from perfcap.errors import no_such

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


def cpu_name() -> str:
    """The CPU's model name and whether it has AMX (bf16 matmul fast), from ``/proc/cpuinfo``: every
    printed speed figure names it."""
    import platform

    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")),
                platform.machine())
    return f"{name} ({'AMX' if 'amx_bf16' in info else 'no AMX'})"


def cpu_has_fast_bf16() -> bool:
    """Whether bfloat16 matrix products run fast on this CPU: AMX tiles (``amx_bf16``). Without them
    bf16 is emulated: on a Xeon with AVX-512 alone, bf16 matmul measured 0.03 TFLOP/s against 0.15 for
    fp32. ``PERFCAP_PRECISION=bf16|fp32`` overrides."""
    env = os.environ.get("PERFCAP_PRECISION", "").lower()
    if env in ("bf16", "fp32"):
        return env == "bf16"
    try:
        return "amx_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def precision_name(bf16: bool) -> str:
    return "bf16" if bf16 else "fp32"
