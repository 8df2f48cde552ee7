import os
import tempfile

import numpy as np
import pytest

from maopose import dome as dome_mod
from maopose.world.people import DEFAULT_POSES


# the worlds the tests start keep their tables of exposures in a folder of the test run, not the user's
os.environ.setdefault("MAOPOSE_CACHE_DIR", tempfile.mkdtemp(prefix="maopose-test-cache-"))


@pytest.fixture(scope="session")
def hd_dome():
    return dome_mod.load_panoptic(kind="hd")


@pytest.fixture(scope="session")
def poses_dir():
    return DEFAULT_POSES


@pytest.fixture
def rng():
    return np.random.default_rng(0)
