"""MPJPE (mm), CamDist (cm), the visibility reward Q and collisions."""

import numpy as np

MISSING_ERROR_MM = 500.0   # the paper's error for a joint with no estimate at all
# A detection at least this confident counts as seeing the joint (fusion leaves out the rest). The CNN
# backbone's heat-map peaks, and the detector fitted to them, put visible joints at 0.22-0.87 and its
# guesses at hidden ones at 0.15-0.81: at 0.5 fusion threw away half of what it sees (fixed rig on
# mafia 116.7 mm against 92.2 at 0.2 and 91.4 at 0.1; docs/BENCHMARKS.md).
VISIBLE_CONFIDENCE = 0.2
SUCCESS_MM = 100.0   # the drones' world: a frame whose target is reconstructed better than this is a success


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


def target_mpjpe_mm(estimate_cm, truth_cm, valid, target):
    """MPJPE (mm) of person `target` alone (the drones' world); NaN where it has no valid joint."""
    k = slice(target, target + 1)
    return mpjpe_mm(estimate_cm[k], truth_cm[k], valid[k])


def mean_joint_distance(a, b, mask=None):
    """(len(a), len(b)) mean distance between poses a (M, J, k) and b (P, J, k) over the joints both
    have (and `mask` (P, J) allows of b's); inf where they share none."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)                              # (M, P, J)
    both = np.isfinite(d) if mask is None else np.isfinite(d) & mask[None]
    return np.where(both.any(-1), np.where(both, d, 0.0).sum(-1) / np.maximum(both.sum(-1), 1), np.inf)


def assign(cost, max_cost=np.inf):
    """(rows, cols) of the Hungarian assignment on `cost` (M, P), leaving out the pairs that cost
    more than `max_cost` or are impossible (inf)."""
    from scipy.optimize import linear_sum_assignment  # here: only people of unknown identity need it (0.4 s of a start)

    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
    keep = np.isfinite(cost[rows, cols]) & (cost[rows, cols] <= max_cost)
    return rows[keep], cols[keep]


def match_people(estimate_cm, truth_cm, valid):
    """Estimated people (M, J, 3) of unknown identity in the truth's order (P, J, 3), NaN for a
    truth person no estimate matches: the Hungarian assignment on mean joint distance, as
    multi-person 3D benchmarks score a bottom-up estimator."""
    out = np.full(truth_cm.shape, np.nan)
    if len(estimate_cm) == 0 or len(truth_cm) == 0:
        return out
    rows, cols = assign(mean_joint_distance(estimate_cm, truth_cm, valid))
    out[cols] = estimate_cm[rows]
    return out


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
    worst = np.where(detected, fraction, np.inf).min(-1, initial=np.inf)  # no people: nobody to see
    return np.where(detected.any(-1), worst, 0.0)


def collisions(viewpoints):
    """(N,) True for each camera that shares its viewpoint with another."""
    viewpoints = np.asarray(viewpoints)
    return (viewpoints[:, None] == viewpoints[None]).sum(1) > 1
