"""`maopose replay`: a recorded session back onto zenoh with its timing, or fusion run again on its
recorded 2D poses and compared with the 3D poses it recorded."""

import time

import numpy as np

from ..errors import InputError
from ..fusion.reconstruct import FusionConfig, Reconstructor
from ..fusion.views import fuse_views, people_of
from ..plumbing.keys import Keys
from ..plumbing.schema import BadMessage, decode, joints_to_wire
from .session import SESSION_METADATA, Session, SessionError, session_dome

MM_PER_CM = 10.0


def read_whole(path, wanted=lambda message: True):
    """The messages `wanted` keeps, from a file that reads to its end, and its session metadata
    (SessionError otherwise). Only the kept ones stay in memory."""
    session = Session(path)
    kept = [m for m in session.messages() if wanted(m)]
    if SESSION_METADATA not in session.metadata:
        raise SessionError(f"{path}: no {SESSION_METADATA} metadata: not a session written by the maopose recorder")
    return kept, session.metadata[SESSION_METADATA]


def publish(path, meta, bus, speed=1.0, as_fast_as_possible=False, stop=None, prefix=None):
    """Put every recorded bus message of a checked file (`read_whole`) back on the bus, spaced as
    recorded (divided by `speed`), streaming it; the recorded key prefix is replaced by `prefix`
    when given. Returns what was published."""
    if speed <= 0:
        raise InputError(f"--speed {speed}: expected a factor > 0")
    recorded_prefix = meta.get("prefix", "maopose")
    start, first_ns, last_ns, count = time.monotonic(), None, None, 0
    for m in Session(path).messages():
        if m.encoding != "msgpack":
            continue
        if stop is not None and stop.is_set():
            break
        first_ns = m.log_ns if first_ns is None else first_ns
        if not as_fast_as_possible:
            wait_s = start + (m.log_ns - first_ns) / 1e9 / speed - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
        key = prefix + m.topic[len(recorded_prefix):] if prefix and m.topic.startswith(recorded_prefix) else m.topic
        bus.put_raw(key, m.data)
        last_ns, count = m.log_ns, count + 1
    return {"messages": count, "recorded_s": (last_ns - first_ns) / 1e9 if count else 0.0,
            "wall_s": time.monotonic() - start}


def fusion_only(path):
    """Fuse every recorded tick again, with the views the fusion service used, in order (the filter
    has memory), and compare with the recorded 3D poses: {"ticks", "max_abs_diff_mm"}."""
    messages, meta = read_whole(path, lambda m: "/pose2d/" in m.topic or m.topic.endswith("/pose3d"))
    keys = Keys(meta.get("prefix", "maopose"))
    dome = session_dome(meta)
    # Sessions recorded before their fusion's confidence cut was written down were fused without one.
    config = FusionConfig(method=meta.get("triangulation", "dlt"),
                          min_confidence=float(meta.get("min_confidence", 0.0)))
    recon = Reconstructor(config, float(meta["fps"]))
    views, recorded, bad = {}, [], 0
    for m in messages:
        kind = keys.kind_of(m.topic)
        if kind not in ("pose2d", "pose3d"):
            continue
        try:
            fields = decode(kind, m.data)
        except BadMessage:
            bad += 1
            continue
        if kind == "pose2d":
            views.setdefault(fields["tick"], {})[fields["camera"]] = fields
        else:
            recorded.append(fields)
    if not recorded:
        raise SessionError(f"{path}: no 3D poses recorded (no {keys.pose3d} messages)")
    worst = 0.0
    for pose in recorded:
        tick = pose["tick"]
        missing = [c for c in pose["views"] if c not in views.get(tick, {})]
        if missing:
            raise SessionError(f"{path}: tick {tick} was fused from cameras {pose['views']} but the 2D poses of "
                               f"{missing} are not in the file")
        _, _, _, estimate = fuse_views(recon, dome, {c: views[tick][c] for c in pose["views"]})
        again = joints_to_wire(people_of(estimate, recon.fresh))
        if again.shape != pose["people"].shape:
            worst = float("inf")
            continue
        diff = np.abs(again - pose["people"])
        if (diff[..., 3] > 0).any():  # a joint known in one and missing in the other
            worst = float("inf")
        worst = max(worst, float(diff[..., :3].max(initial=0.0)) * MM_PER_CM)
    return {"ticks": len(recorded), "max_abs_diff_mm": worst, "bad_messages": bad}
