"""Shared fixtures: seeded generators and the shipped scenarios' truth trajectories."""
import os
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: see kns_service/cli.py
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def paper_gnss_trajectory():
    from sim_link.scenario import load_scenario
    return load_scenario("paper-gnss").trajectory.build()
