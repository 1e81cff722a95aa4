"""Where perfcap finds the shared data: one setting, ``PERFCAP_SHARED``, default ``../shared``.

``../shared`` is taken relative to the repository root (the folder holding ``pyproject.toml``), so
commands work from any working directory of a checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

from perfcap.errors import PerfcapError

REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_dir() -> Path:
    """The shared data folder: ``$PERFCAP_SHARED`` or ``<repo>/../shared``."""
    env = os.environ.get("PERFCAP_SHARED")
    return Path(env) if env else (REPO_ROOT.parent / "shared")


def shared_path(*parts: str, must_exist: bool = True) -> Path:
    """A path under the shared folder; a clear error when it is missing."""
    p = shared_dir().joinpath(*parts)
    if must_exist and not p.exists():
        raise PerfcapError(
            f"shared data not found: {p} (set PERFCAP_SHARED to the folder holding data/, default ../shared)"
        )
    return p
