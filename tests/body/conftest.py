"""Shared fixtures for body tests: a small real database (a few Bandai takes from ../shared)."""

from __future__ import annotations

import numpy as np
import pytest

from perfcap.config import shared_path

TAKES = [
    "dataset-1/dataset-1_walk_normal_001.bvh.gz",
    "dataset-1/dataset-1_kick_normal_001.bvh.gz",
    "dataset-1/dataset-1_walk_normal_002.bvh.gz",
    "dataset-2/dataset-2_walk-turn-left_normal_001.bvh.gz",
]


def take_paths() -> list[str]:
    root = shared_path("data", "mocap", "bandai-namco")
    paths = [root / t for t in TAKES]
    return [str(p) for p in paths if p.exists()] or [str(next(root.glob("dataset-1/*.bvh.gz")))]


@pytest.fixture(scope="session")
def bandai_takes() -> list[str]:
    return take_paths()


@pytest.fixture(scope="session")
def small_db_path(tmp_path_factory):
    from perfcap.body.data import prepare_database

    out = tmp_path_factory.mktemp("db") / "small.npz"
    prepare_database(take_paths(), out, log=None)
    return out


@pytest.fixture(scope="session")
def small_db(small_db_path):
    from perfcap.body.data import load_database

    return load_database(small_db_path)


@pytest.fixture(scope="session")
def layout():
    from perfcap.body.layout import read_layout

    return read_layout()


@pytest.fixture
def gen():
    import torch

    return torch.Generator().manual_seed(0)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
