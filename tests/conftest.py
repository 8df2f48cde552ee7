import os
import tempfile

# senders check what they put as their receivers will (plumbing/schema.CHECK_SENT), in this process
# and in the services it starts; set before maopose is imported
os.environ["MAOPOSE_CHECK_SENT"] = "1"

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
