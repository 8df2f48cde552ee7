"""The world's side of a tick on the bus: what every viewpoint images in every frame (Exposures),
one tick's exposure simulated (expose) and put as a frame per camera and the truth (publish), the
drones' virtual dome following fusion's estimate (Follower), and each camera's rendered image
(RenderedImages)."""

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..plumbing.bus import now_ns
from ..plumbing.node import scene_frame
from ..plumbing.schema import joints_from_wire
from ..skeleton import J
from . import exposures_cache


PRECOMPUTE_MAX_BYTES = 256 * 2**20


class Exposures:
    """What every viewpoint images in every frame of the scene, computed before the first tick when
    it fits in PRECOMPUTE_MAX_BYTES (the scene is scripted, as the in-process World computes all
    viewpoints of a tick at once; the arrays are the same): a tick's capture is then a lookup and
    the simulation stops costing the free-running rate. Otherwise computed per tick. `cache`: a
    folder the table is kept in between runs and read from by a later world of the same scene and
    cameras, or by a restarted one (seconds sooner: world/exposures_cache.py); None: none."""

    def __init__(self, world, cache=None):
        self.world = world
        bytes_per_view = world.people.joints_cm[0].size // 3 * (2 * 8 + 8 + 1 + 1 + 16 / J)  # uv, depth, masks, geometry
        self.table, self.read_from = None, None
        if bytes_per_view * world.dome.size * world.frames > PRECOMPUTE_MAX_BYTES:
            return
        path = Path(cache) / f"{exposures_cache.key_of(world)}.npz" if cache else None
        self.table = self._fits(exposures_cache.read(path)) if path else None   # None where there is none
        if self.table is not None:
            self.read_from = path
            return
        everyone = np.arange(world.dome.size)
        # frames side by side on every core: the occlusion test's numpy work lets go of the GIL,
        # and the first tick waits for this table (3 s of CPU for the default scene)
        with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
            per_frame = list(pool.map(lambda f: (*world.capture(f, everyone), *world.geometry(f, everyone)),
                                      range(world.frames)))
        self.table = [np.stack(arrays) for arrays in zip(*per_frame)]
        if path:
            try:
                exposures_cache.write(path, self.table)
            except OSError as exc:  # a read-only home: the run goes on, computing it next time too
                logging.getLogger("maopose.world").warning("cannot keep the table of exposures in %s: %s",
                                                           cache, exc)

    def _fits(self, table):
        """`table` if it has this world's frames, viewpoints and people, else None."""
        people = self.world.people.joints_cm.shape[1]
        if table and table[0].shape[:3] == (self.world.frames, self.world.dome.size, people):
            return table
        return None

    def __call__(self, frame, viewpoints):
        if self.table is None:
            return (*self.world.capture(frame, viewpoints), *self.world.geometry(frame, viewpoints))
        return tuple(a[frame, viewpoints] for a in self.table)


class Follower:
    """The drones' virtual dome follows fusion's estimate of the target (its `pose3d`, people by
    identity). Before a capture the world waits, up to `wait_s` and only while a fusion service lives,
    for the last tick's estimate, as `maopose eval` centres each tick on the tick before; without
    it the dome stays where the last estimate put it."""

    def __init__(self, bus, world, wait_s):
        self.world, self.wait_s = world, wait_s
        self.cond, self.followed, self.fusions = threading.Condition(), -1, set()
        bus.watch_alive("fusion", self._presence)
        bus.subscribe(bus.keys.pose3d, "pose3d", lambda key, message: self.follow(message))

    def _presence(self, ident, present):
        with self.cond:
            (self.fusions.add if present else self.fusions.discard)(ident)
            self.cond.notify_all()

    def follow(self, pose3d):
        P = self.world.people.count
        estimate = np.full((P, J, 3), np.nan)
        ids = pose3d["ids"]
        keep = (ids >= 0) & (ids < P)
        estimate[ids[keep]] = joints_from_wire(pose3d["people"][keep])[..., :3]
        self.world.follow(scene_frame(pose3d["tick"], self.world.frames), estimate)
        with self.cond:
            self.followed = max(self.followed, pose3d["tick"])
            self.cond.notify_all()

    def wait_for(self, tick, stop):
        deadline = time.monotonic() + self.wait_s
        with self.cond:
            while self.followed < tick and self.fusions and not stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self.cond.wait(left)


def image_size(text):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--image-size {text!r}: expected WxH in pixels, e.g. 456x256") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise InputError(f"--image-size {text!r}: expected 16 to 4096 px a side")
    return w, h


class RenderedImages:
    """Each camera's image drawn by the renderer."""

    def __init__(self, seed, size_px, world):
        from .render import Renderer  # OpenCV: loaded only by a world that renders

        self.renderer, self.world = Renderer(seed, size_px, world.people.chairs), world

    def __call__(self, frame, vp):
        from .render import Camera

        joints, valid = self.world.truth(frame)
        return self.renderer.render(joints, valid, Camera.of(self.world.dome, vp, self.renderer.size_px), vp)


def expose(world, exposures, tick, viewpoints, frames, images=None, previous=None):
    """Simulate the exposure of `tick` at `viewpoints` (or read the recorded one): its frames'
    fields but the time stamp, and the seconds it took (the `capture` stage, rendering or decoding
    included). `exposures` None: the drones' world, whose cameras fly from `previous` (the last
    tick's viewpoints) towards `viewpoints` first."""
    start = time.perf_counter()
    frame = scene_frame(tick, frames)
    poses, flown = [None] * len(viewpoints), None
    if exposures is None:
        rig, travel = world.place(frame, viewpoints, previous)
        flown = dict(positions_cm=rig.positions, travel_cm=travel, collided=world.collided(frame, rig.positions),
                     target=world.target, centre_cm=world.look_point(frame))
        uv, depth, in_view, seen = world.capture(frame, viewpoints, rig)
        elevation, facing = world.geometry(frame, viewpoints, rig)
        poses = np.concatenate([rig.R, rig.t[..., None]], -1)
    else:
        uv, depth, in_view, seen, elevation, facing = exposures(frame, viewpoints)
    joints, valid = world.truth(frame)
    pictures = [{}] * len(viewpoints)
    if images is not None:
        from .render import encode_jpeg

        pictures = []
        for vp in viewpoints:
            image = images(frame, vp)
            pictures.append({} if image is None else {"image": encode_jpeg(image), "image_encoding": "jpeg",
                                                      "image_size_px": [image.shape[1], image.shape[0]]})
    cameras = [dict(camera=camera, viewpoint=int(vp), seed=world.seed,
                    resolution_px=[int(x) for x in world.dome.resolution[vp]],
                    uv_px=np.where(in_view[camera, ..., None], uv[camera], 0.0), depth_cm=depth[camera],
                    in_view=in_view[camera], seen=seen[camera], valid=valid, elevation_deg=elevation[camera],
                    facing_cos=facing[camera], camera_pose=poses[camera], **pictures[camera])
               for camera, vp in enumerate(viewpoints)]
    return Exposure(tick, cameras, np.where(valid[..., None], joints, 0.0), valid, flown,
                    time.perf_counter() - start)


@dataclass
class Exposure:
    """One tick's frames as the cameras took them, not yet stamped and sent."""
    tick: int
    cameras: list           # per camera: its frame's fields
    joints_cm: np.ndarray   # the truth
    valid: np.ndarray
    flown: dict             # the drones' flight (None in the dome)
    stage_s: float          # what simulating the exposure took


def publish(bus, exposure):
    """Stamp an exposure and put its frames and truth: capture_ns is when the frames go out, as a
    camera stamps an image when it has one."""
    capture_ns = now_ns()
    bus.telemetry.observe_stage("capture", exposure.stage_s)
    header = dict(tick=exposure.tick, capture_ns=capture_ns, stage_s=exposure.stage_s)
    for fields in exposure.cameras:  # the frames first: the commit waits for them, not for the truth
        bus.put(bus.keys.frame(fields["camera"]), "frame", **header, **fields)
    bus.put(bus.keys.truth, "truth", **header, joints_cm=exposure.joints_cm, valid=exposure.valid)
    if exposure.flown is not None:
        bus.put(bus.keys.drones, "drones", tick=exposure.tick, capture_ns=capture_ns, **exposure.flown)
