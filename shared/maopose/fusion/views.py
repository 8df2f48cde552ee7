"""One tick's 2D views (decoded `pose2d` messages) -> 3D people: the step the fusion service runs
live and `maopose replay --fusion-only` runs again on a recorded session."""

import numpy as np

from ..schema import joints_from_wire
from ..skeleton import J
from .triangulation import Cameras


def detections_of(views):
    """views {camera: pose2d fields} -> (cameras in order, detections (V, P, J, 3) with NaN where
    missing, viewpoints (V,)). People are placed by their identity."""
    cams = sorted(views)
    P = max(views[c]["id_space"] for c in cams)
    detections = np.full((len(cams), P, J, 3), np.nan)
    detections[..., 2] = 0.0
    for v, c in enumerate(cams):
        detections[v, views[c]["ids"]] = joints_from_wire(views[c]["people"])
    return cams, detections, np.array([views[c]["viewpoint"] for c in cams])


def fuse_views(recon, dome, views):
    """Triangulate and filter one tick with `recon` (stateful: call it tick after tick).
    Returns (cameras, detections, viewpoints, estimate (P, J, 3) cm with NaN where unknown)."""
    cams, detections, viewpoints = detections_of(views)
    estimate = recon.update(Cameras.from_dome(dome, viewpoints), detections)
    return cams, detections, viewpoints, estimate


def people_of(estimate):
    """(P, J, 3) estimate -> (P, J, 4) with a confidence column, as `pose3d` carries it."""
    return np.concatenate([estimate, np.isfinite(estimate).all(-1, keepdims=True).astype(float)], -1)
