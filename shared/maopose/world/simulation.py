"""The world: people, a dome of viewpoints and the detector, observed tick by tick.

What every viewpoint sees at a tick is computed once for all viewpoints and cached, so planners that
look at many candidates (Greedy) and the batched training environment pay for it once.
"""

from dataclasses import dataclass

import numpy as np

from ..fusion.triangulation import Cameras
from ..metrics import collisions
from .detector import default_detector, detect, in_image, project, view_geometry
from .sight import occluded


@dataclass
class Observation:
    uv_px: np.ndarray        # (V, P, J, 2) true projections
    depth_cm: np.ndarray     # (V, P, J) depth along the optical axis
    in_view: np.ndarray      # (V, P, J) inside the image
    seen: np.ndarray         # (V, P, J) inside the image and not hidden by a body
    detections: np.ndarray   # (V, P, J, 3) the detector's x_px, y_px, confidence


@dataclass
class Rig:
    """Cameras placed in the world for one tick: intrinsics, pose, image size and centres (V, ...)."""
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    resolution: np.ndarray
    positions: np.ndarray

    @classmethod
    def of_dome(cls, dome, viewpoints):
        return cls(dome.K[viewpoints], dome.dist[viewpoints], dome.R[viewpoints], dome.t[viewpoints],
                   dome.resolution[viewpoints], dome.positions[viewpoints])

    def moving_cameras(self, scale_cm):
        """The fusion Cameras, normalised round their centroid: the bus's fusion, which knows only the
        poses a moving camera's frames carry, normalises them the same way."""
        return Cameras.around_centroid(self.K, self.dist, self.R, self.t, scale_cm)


@dataclass
class Shot:
    """A tick's capture by the committed cameras: where they were, what they saw, how far each
    travelled to get there (cm) and which of them collided."""
    cameras: Cameras
    observation: Observation
    travel_cm: np.ndarray    # (N,)
    collisions: np.ndarray   # (N,) bool


class World:
    target = None   # the person a world follows (the drones' world); None: everyone counts alike

    def __init__(self, people, dome, seed=0, detector=None, cache=True, pixels=None, scene=None):
        """`detector` a DetectorConfig (None: the default, fitted one); `pixels(world, tick, viewpoints,
        uv_px)`: detections from images (backbones/in_process.py) in place of the detector model;
        `scene` the name the people were made from (planners that study other seeds of it read it)."""
        self.people, self.dome, self.seed, self.pixels, self.scene = people, dome, seed, pixels, scene
        self.detector = detector or default_detector()
        self._cache = {} if cache else None

    @property
    def frames(self):
        return self.people.frames

    def truth(self, tick):
        return self.people.joints_cm[tick], self.people.valid[tick]

    def with_seed(self, seed):
        """The same people and cameras with the detector's draws of another seed, uncached."""
        return World(self.people, self.dome, seed, self.detector, cache=False, scene=self.scene)

    def rig(self, tick, viewpoints):
        """The cameras at `viewpoints` of the dome as placed at `tick` (the dome world's never moves)."""
        return Rig.of_dome(self.dome, viewpoints)

    def cameras(self, tick, viewpoints=None):
        """The fusion Cameras of `viewpoints` (default: all) at `tick`."""
        vps = np.arange(self.dome.size) if viewpoints is None else viewpoints
        return Cameras.from_dome(self.dome, vps)

    def observe(self, tick, viewpoints=None):
        """What the given viewpoints (default: all) see at `tick`."""
        if self._cache is not None:
            if tick not in self._cache:
                self._cache[tick] = self._observe(tick, np.arange(self.dome.size))
            full = self._cache[tick]
            if viewpoints is None:
                return full
            return Observation(*(getattr(full, f)[viewpoints] for f in Observation.__dataclass_fields__))
        vps = np.arange(self.dome.size) if viewpoints is None else np.asarray(viewpoints)
        return self._observe(tick, vps)

    def shoot(self, tick, viewpoints, previous):
        """The committed cameras' capture of `tick` at `viewpoints` (N,), coming from `previous` (None
        at the first tick). On the dome a camera is where it was sent."""
        travel = np.zeros(len(viewpoints)) if previous is None else self.dome.geodesic_cm(previous, viewpoints)
        return Shot(self.cameras(tick, viewpoints), self.observe(tick, viewpoints), travel, collisions(viewpoints))

    def follow(self, tick, estimate_cm):
        """What the cameras reconstructed at `tick` (P, J, 3): the dome ignores it."""

    def forget(self):
        """Drop the cached observations (a caller that keeps its own copy frees the memory)."""
        if self._cache is not None:
            self._cache.clear()

    def capture(self, tick, vps, rig=None):
        """What the cameras at `vps` (or `rig`) image at `tick`, before any detector: true projections,
        depths, in-image and unoccluded masks (V, P, J ...). The world service publishes this per camera."""
        rig = rig or self.rig(tick, vps)
        joints, valid = self.truth(tick)
        P, J = valid.shape
        V = len(rig.K)
        uv, z, rn = project(joints.reshape(-1, 3), rig.K, rig.dist, rig.R, rig.t)
        inside = in_image(uv, z, rn, rig.K, rig.resolution).reshape(V, P, J)
        uv, z = uv.reshape(V, P, J, 2), z.reshape(V, P, J)
        seen = inside & ~occluded(joints, valid, rig.positions)
        return uv, z, inside, seen

    def geometry(self, tick, vps, rig=None):
        """(elevation_deg, facing_cos), each (V, P): how each camera at `vps` sees each person at
        `tick` (detector.view_geometry); the world service publishes it with each frame."""
        joints, valid = self.truth(tick)
        return view_geometry(joints, valid, (rig or self.rig(tick, vps)).positions)

    def _observe(self, tick, vps, rig=None):
        rig = rig or self.rig(tick, vps)
        uv, z, inside, seen = self.capture(tick, vps, rig)
        if self.pixels is not None:
            dets = self.pixels(self, tick, vps, uv)
        else:
            dets = detect(uv, seen, inside, self.truth(tick)[1], rig.resolution, self.seed, tick, vps,
                          self.detector, self.geometry(tick, vps, rig))
        return Observation(uv, z, inside, seen, dets)
