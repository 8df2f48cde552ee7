"""The world: people, a dome of viewpoints and the detector, observed tick by tick.

What every viewpoint sees at a tick is computed once for all viewpoints and cached, so planners that
look at many candidates (Greedy) and the batched training environment pay for it once.
"""

from dataclasses import dataclass

import numpy as np

from .detector import default_detector, detect, in_image, project, view_geometry
from .sight import occluded


@dataclass
class Observation:
    uv_px: np.ndarray        # (V, P, J, 2) true projections
    depth_cm: np.ndarray     # (V, P, J) depth along the optical axis
    in_view: np.ndarray      # (V, P, J) inside the image
    seen: np.ndarray         # (V, P, J) inside the image and not hidden by a body
    detections: np.ndarray   # (V, P, J, 3) the detector's x_px, y_px, confidence


class World:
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

    def forget(self):
        """Drop the cached observations (a caller that keeps its own copy frees the memory)."""
        if self._cache is not None:
            self._cache.clear()

    def capture(self, tick, vps):
        """What the cameras at `vps` image at `tick`, before any detector: true projections, depths,
        in-image and unoccluded masks (V, P, J ...). The world service publishes this per camera."""
        d = self.dome
        joints, valid = self.truth(tick)
        P, J = valid.shape
        uv, z, rn = project(joints.reshape(-1, 3), d.K[vps], d.dist[vps], d.R[vps], d.t[vps])
        inside = in_image(uv, z, rn, d.K[vps], d.resolution[vps]).reshape(len(vps), P, J)
        uv, z = uv.reshape(len(vps), P, J, 2), z.reshape(len(vps), P, J)
        seen = inside & ~occluded(joints, valid, d.positions[vps])
        return uv, z, inside, seen

    def geometry(self, tick, vps):
        """(elevation_deg, facing_cos), each (V, P): how each camera at `vps` sees each person at
        `tick` (detector.view_geometry); the world service publishes it with each frame."""
        joints, valid = self.truth(tick)
        return view_geometry(joints, valid, self.dome.positions[vps])

    def _observe(self, tick, vps):
        uv, z, inside, seen = self.capture(tick, vps)
        if self.pixels is not None:
            dets = self.pixels(self, tick, vps, uv)
        else:
            dets = detect(uv, seen, inside, self.truth(tick)[1], self.dome.resolution[vps], self.seed, tick, vps,
                          self.detector, self.geometry(tick, vps))
        return Observation(uv, z, inside, seen, dets)
