"""One tick's 2D views (decoded `pose2d` messages) -> 3D people: the step the fusion service runs
live and `maopose replay --fusion-only` runs again on a recorded session."""

import numpy as np

from ..plumbing.schema import joints_from_wire
from ..skeleton import J
from .triangulation import Cameras


def known_ids(views):
    """Whether every view's people come with identities (the sim backbone's) or none do (a CNN's)."""
    return all(v["id_space"] > 0 for v in views.values())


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


def cameras_of(dome, views, viewpoints):
    """The Cameras of a tick's views: at their viewpoints' calibrations, or where each view's
    `camera_pose` says a moving camera was (normalised round their centroid, as the drones' world
    normalises them)."""
    if all(v.get("camera_pose") is None for v in views):
        return Cameras.from_dome(dome, viewpoints)
    if any(v.get("camera_pose") is None for v in views):
        raise ValueError("some views carry a camera pose and some do not")
    pose = np.stack([v["camera_pose"] for v in views])
    return Cameras.around_centroid(dome.K[viewpoints], dome.dist[viewpoints], pose[:, :, :3], pose[:, :, 3],
                                   dome.radius_cm)


def fuse_views(recon, dome, views):
    """Triangulate and filter one tick with `recon` (stateful: call it tick after tick); people
    without identities are associated across views first. Returns (cameras, detections (V, P, J, 3)
    as associated, viewpoints, estimate (P, J, 3) cm with NaN where unknown)."""
    cams = sorted(views)
    viewpoints = np.array([views[c]["viewpoint"] for c in cams])
    cameras = cameras_of(dome, [views[c] for c in cams], viewpoints)
    if known_ids(views):
        _, detections, _ = detections_of(views)
        return cams, detections, viewpoints, recon.update(cameras, detections)
    detections = recon.group_views(cameras, [joints_from_wire(views[c]["people"]) for c in cams])
    return cams, detections, viewpoints, recon.update(cameras, detections, known_ids=False)


HELD_CONFIDENCE = 0.5   # a joint not triangulated this tick, carried from an earlier one


def people_of(estimate, fresh=None):
    """(P, J, 3) estimate -> (P, J, 4) with a confidence column, as `pose3d` carries it: 1 for a joint
    triangulated this tick (`fresh`, (P, J) bool; all when None), HELD_CONFIDENCE for one carried
    from an earlier tick, 0 for one never seen."""
    known = np.isfinite(estimate).all(-1)
    now = known if fresh is None or fresh.shape != known.shape else known & fresh
    confidence = np.where(now, 1.0, np.where(known, HELD_CONFIDENCE, 0.0))
    return np.concatenate([estimate, confidence[..., None]], -1)
