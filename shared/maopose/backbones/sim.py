"""The simulated 2D backbone: the world's detector model run on a camera's frame (true projections
and occlusion), seeded by (world seed, tick, viewpoint) exactly as the in-process World does."""

import numpy as np

from ..world import features
from ..world.detector import detect
from . import Backend, Inference


class SimBackend(Backend):
    name = "sim"

    def __init__(self, detector=None):
        self.detector = detector  # None: the default (fitted) detector

    def feature_shape(self, resolution_px):
        return features.feature_shape(tuple(resolution_px)).as_tuple()

    def infer(self, frame):
        return self.infer_batch([frame])[0]

    def infer_batch(self, frames):
        """One detect and one render for the cameras of one tick (the same draws and maps as one
        camera at a time, bit for bit: each view's noise is seeded by its viewpoint, and each map sums
        its own points in the same order); frames that do not share a tick are run apart."""
        first = frames[0]
        if len(frames) > 1 and not all(f["tick"] == first["tick"] and f["seed"] == first["seed"]
                                       and f["resolution_px"] == first["resolution_px"]
                                       and np.array_equal(f["valid"], first["valid"]) for f in frames):
            return [self.infer_batch([f])[0] for f in frames]
        resolution = np.array([f["resolution_px"] for f in frames], dtype=float)
        detections = detect(np.stack([f["uv_px"] for f in frames]), np.stack([f["seen"] for f in frames]),
                            np.stack([f["in_view"] for f in frames]), first["valid"], resolution, first["seed"],
                            first["tick"], [f["viewpoint"] for f in frames], self.detector, geometry_of(frames))
        feature = features.render(detections, np.stack([f["depth_cm"] for f in frames]),
                                  tuple(first["resolution_px"])).astype(features.WIRE_DTYPE)
        detected = np.isfinite(detections[..., 0]).any(-1)                            # (V, P)
        n_people = features.people_detected(detections)
        return [Inference(d[seen], np.flatnonzero(seen).astype(np.int32), len(seen), f, int(n))
                for d, seen, f, n in zip(detections, detected, feature, n_people)]


def geometry_of(frames):
    """The frames' (elevation_deg, facing_cos), each (V, P), as the world publishes them: the
    detector's errors depend on them, so a frame with people and without them cannot be detected."""
    if any(f.get("elevation_deg") is None or f.get("facing_cos") is None for f in frames):
        if len(frames[0]["valid"]) == 0:
            return None
        raise ValueError("a frame with people but no elevation_deg/facing_cos: the sim backbone needs the "
                         "world's view geometry")
    return np.stack([f["elevation_deg"] for f in frames]), np.stack([f["facing_cos"] for f in frames])
