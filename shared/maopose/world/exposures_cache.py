"""The world's table of exposures kept on disk between runs: what every viewpoint images in every
frame of a scripted scene depends only on the people, the cameras and the code that projects and
occludes, so a second `maopose up` of the same scene reads it (0.1 s) instead of computing it (3 s
of CPU for the default scene). A table is found by a hash of exactly those inputs (the people's
joints, the cameras' calibration and the source of the modules that compute it): a change to any
of them is a new file, never a stale table. The folder keeps the KEEP most recently used tables."""

import hashlib
import os
import time
from pathlib import Path

import numpy as np

from .. import skeleton
from . import detector, sight, simulation

KEEP = 4   # tables of 22 MB each for the default scene


def default_folder():
    """$MAOPOSE_CACHE_DIR/exposures, else the user's cache folder ($XDG_CACHE_HOME or ~/.cache)."""
    root = os.environ.get("MAOPOSE_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "maopose"
    return Path(root) / "exposures"


def key_of(world):
    """The hash of what the table of `world` is computed from."""
    h = hashlib.sha256()
    dome = world.dome
    for array in (world.people.joints_cm, world.people.valid, dome.K, dome.dist, dome.R, dome.t, dome.resolution,
                  dome.positions):
        a = np.ascontiguousarray(array)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    for module in (sight, detector, simulation, skeleton):
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()[:32]


def read(path):
    """The arrays saved at `path`, or None where there is no readable table."""
    try:
        with np.load(path) as saved:
            table = [saved[name] for name in saved.files]
    except (OSError, ValueError, EOFError):
        return None
    try:
        os.utime(path)   # most recently used
    except OSError:      # a folder this user may read but not write: it is kept by age of writing alone
        pass
    return table


def write(path, table):
    """Save atomically (a process killed while writing leaves no half table), then keep the KEEP
    most recently used tables of the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.{os.getpid()}.partial.npz")
    np.savez(partial, *table)
    os.replace(partial, path)
    tables = sorted(path.parent.glob("*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
    partial_left = [p for p in tables if p.name.endswith(".partial.npz") and time.time() - p.stat().st_mtime > 3600]
    for old in [p for p in tables if not p.name.endswith(".partial.npz")][KEEP:] + partial_left:
        old.unlink(missing_ok=True)   # and a writer's that was killed an hour ago or more
