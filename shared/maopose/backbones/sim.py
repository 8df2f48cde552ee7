"""The simulated 2D backbone: the world's detector model run on a camera's frame (true projections
and occlusion), seeded by (world seed, tick, viewpoint) exactly as the in-process World does."""

import numpy as np

from ..world import features
from ..world.detector import DetectorConfig, detect
from . import Backend, Inference


class SimBackend(Backend):
    name = "sim"

    def __init__(self, detector=DetectorConfig()):
        self.detector = detector

    def feature_shape(self, resolution_px):
        return features.feature_shape(tuple(resolution_px)).as_tuple()

    def infer(self, frame):
        resolution = np.array([frame["resolution_px"]], dtype=float)
        seed, tick, vp = frame["seed"], frame["tick"], frame["viewpoint"]
        detections = detect(frame["uv_px"][None], frame["seen"][None], frame["in_view"][None], frame["valid"],
                            resolution, seed, tick, [vp], self.detector)
        feature = features.render(detections, frame["depth_cm"][None], tuple(frame["resolution_px"]))
        detected = np.isfinite(detections[0, ..., 0]).any(-1)
        return Inference(detections[0][detected], np.flatnonzero(detected).astype(np.int32), len(detected),
                         feature[0].astype(features.WIRE_DTYPE), int(features.people_detected(detections[0])))
