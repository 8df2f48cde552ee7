"""MPJPE (mm), CamDist (cm), the visibility reward Q and collisions."""

import numpy as np

MISSING_ERROR_MM = 500.0   # the paper's error for a joint with no estimate at all
VISIBLE_CONFIDENCE = 0.5   # a detection at least this confident counts as seeing the joint


def joint_errors_mm(estimate_cm, truth_cm, valid):
    """(P, J) error in mm of every valid truth joint; 500 mm where there is no estimate; NaN where the
    truth joint is invalid."""
    err = np.linalg.norm(estimate_cm - truth_cm, axis=-1) * 10.0
    err = np.where(np.isfinite(err), err, MISSING_ERROR_MM)
    return np.where(valid, err, np.nan)


def mpjpe_mm(estimate_cm, truth_cm, valid):
    """Mean per-joint position error (mm) over the valid truth joints of one frame."""
    err = joint_errors_mm(estimate_cm, truth_cm, valid)
    return float(np.nanmean(err)) if np.isfinite(err).any() else float("nan")


def camdist_cm(dome, previous, current):
    """Mean geodesic distance (cm) the cameras travelled between two frames."""
    return float(np.mean(dome.geodesic_cm(np.asarray(previous), np.asarray(current))))


def visibility_per_person(detections, min_confidence=VISIBLE_CONFIDENCE):
    """(..., P) fraction of each person's joints detected confidently in >= 2 of the views
    (detections (..., V, P, J, 3)), and (..., P) whether any view detects the person."""
    seen_twice = (np.nan_to_num(detections[..., 2]) >= min_confidence).sum(-3) >= 2     # (..., P, J)
    detected = np.isfinite(detections[..., 0]).any(-1).any(-2)                          # (..., P)
    return seen_twice.mean(-1), detected


def visibility_reward(detections, min_confidence=VISIBLE_CONFIDENCE):
    """Q: min over people of the fraction of joints detected confidently in >= 2 views.

    Self-supervised: it reads the detections (..., V, P, J, 3) only, so it counts the people some view
    detects. Returns (...,); 0 where no view detects anyone.
    """
    fraction, detected = visibility_per_person(detections, min_confidence)
    worst = np.where(detected, fraction, np.inf).min(-1)
    return np.where(detected.any(-1), worst, 0.0)


def collisions(viewpoints):
    """(N,) True for each camera that shares its viewpoint with another."""
    viewpoints = np.asarray(viewpoints)
    return (viewpoints[:, None] == viewpoints[None]).sum(1) > 1
