"""Triangulation of 2D joints from several calibrated views, batched over all joints at once.

Two methods:
- `triangulate` / `solve_views`: confidence-weighted multi-view DLT; where a view reprojects far
  off, every pair of views proposes a point and the one most views agree with picks the inliers
  (views dropped by reprojection error, as in EasyMocap and Pose2Sim, but robust to two bad views);
- `triangulate_pairwise_median`: the MAO-Pose paper's: every pair of views triangulated, the median taken.
Each view contributes its share of the DLT normal equations; a set of views sums its shares and is
solved as a 3x3 system, in coordinates normalised around the dome (Hartley), so that noise-free
input comes back to 1e-6 cm or better. NaN or infinite input is left out, never propagated.
"""

import warnings
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)


@dataclass
class Cameras:
    """The cameras of one tick: K (V, 3, 3), dist (V, 5), R (V, 3, 3), t (V, 3), with the world
    normalisation used for conditioning."""
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    center_cm: np.ndarray = None
    scale_cm: float = 300.0

    def __post_init__(self):
        if self.center_cm is None:
            self.center_cm = np.zeros(3)
        # Projection from normalised world coords (X - c) / s to normalised image coords: [R s | R c + t].
        self.P = np.concatenate([self.R * self.scale_cm, (self.R @ self.center_cm + self.t)[..., None]], axis=-1)
        self.focal_px = 0.5 * (self.K[:, 0, 0] + self.K[:, 1, 1])

    @classmethod
    def from_dome(cls, dome, viewpoints):
        return cls(dome.K[viewpoints], dome.dist[viewpoints], dome.R[viewpoints], dome.t[viewpoints],
                   dome.center, dome.radius_cm)

    @classmethod
    def around_centroid(cls, K, dist, R, t, scale_cm):
        """Cameras placed anywhere (moving ones), normalised round the centroid of their centres."""
        return cls(K, dist, R, t, -np.einsum("vji,vj->vi", R, t).mean(0), scale_cm)

    def __len__(self):
        return len(self.K)


def undistort(points_px, K, dist):
    """Pixels (V, N, 2) -> normalised, undistorted image coords (V, N, 2), by OpenCV's iterative
    inverse run to convergence (its default of 5 steps leaves ~1e-5 of error at the image corners).
    Missing (NaN) points come back as NaN."""
    missing = ~np.isfinite(points_px).all(-1)
    # Missing points are put at the principal point, where the iteration converges at once.
    points = np.where(missing[..., None], K[:, None, :2, 2], points_px).astype(float)
    out = np.empty(points.shape)
    for v in range(len(K)):  # one call per camera; each call is vectorised over all points
        out[v] = cv2.undistortPoints(points[v][:, None], K[v], dist[v], criteria=UNDISTORT_CRITERIA)[:, 0]
    out[missing] = np.nan
    return out


@lru_cache(maxsize=None)
def _pairs(n_views):
    return np.triu_indices(n_views, 1)


def normal_matrices(P, xy, w):
    """Each view's share of the DLT normal equations: (..., V, N, 4, 4), zero where a view is missing.

    The DLT rows of a view are w (x P3 - P1) and w (y P3 - P2); the normal matrix of a set of views
    is the sum of its views' shares, so sets that share views (pairs, greedy candidates) reuse them.
    """
    ok = (w > 0) & np.isfinite(xy).all(-1)
    xy = np.where(ok[..., None], xy, 0.0)
    rows = (xy[..., :, None] * P[..., None, 2:3, :] - P[..., None, 0:2, :]) * np.where(ok, w, 0.0)[..., None, None]
    rx, ry = rows[..., 0, :], rows[..., 1, :]
    return rx[..., :, None] * rx[..., None, :] + ry[..., :, None] * ry[..., None, :]   # (..., V, N, 4, 4)


def solve_normal(ata, n_views):
    """X (..., N, 3) from summed normal matrices (..., N, 4, 4): with the homogeneous coordinate fixed
    to 1 (the point is never near infinity in the normalised world) the system is 3x3, solved in one
    batch; NaN where fewer than 2 views weigh in."""
    # Cramer's rule on the symmetric 3x3 system, written out: 4x faster than batched LAPACK calls.
    a, b, c = ata[..., 0, 0], ata[..., 0, 1], ata[..., 0, 2]
    d, e, f = ata[..., 1, 1], ata[..., 1, 2], ata[..., 2, 2]
    r0, r1, r2 = -ata[..., 0, 3], -ata[..., 1, 3], -ata[..., 2, 3]
    m00, m01, m02 = d * f - e * e, c * e - b * f, b * e - c * d
    m11, m12, m22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * m00 + b * m01 + c * m02
    ok = (n_views >= 2) & (np.abs(det) > 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / det, np.nan)
    return np.stack([(m00 * r0 + m01 * r1 + m02 * r2) * inv, (m01 * r0 + m11 * r1 + m12 * r2) * inv,
                     (m02 * r0 + m12 * r1 + m22 * r2) * inv], -1)


def _weights(points, min_confidence):
    ok = np.isfinite(points).all(-1) & (points[..., 2] > 0) & (points[..., 2] >= min_confidence)
    return np.where(ok, points[..., 2], 0.0), ok


def reprojection_error_px(P, X, xy, focal_px):
    """Pixel distance between points X (..., N, 3) projected by P (..., V, 3, 4) and xy (..., V, N, 2)."""
    cam = X[..., None, :, :] @ np.swapaxes(P[..., :3], -1, -2) + P[..., None, :, 3]     # (..., V, N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx, dy = cam[..., 0] / cam[..., 2] - xy[..., 0], cam[..., 1] / cam[..., 2] - xy[..., 1]
    return np.sqrt(dx * dx + dy * dy) * focal_px[..., None]


def _consensus_views(P, xy, normal, used, focal_px, outlier_px, min_views):
    """Inlier views of M points, each with its own cameras, by exhaustive pair hypotheses: every pair
    of views proposes a point, the proposal most views agree with (ties: smallest total error) picks
    the views. P (M, V, 3, 4), xy (M, V, 2), normal (M, V, 4, 4), used (M, V), focal_px (M, V)."""
    i, j = _pairs(used.shape[1])
    Xq = solve_normal(normal[:, i] + normal[:, j], used[:, i].astype(int) + used[:, j])      # (M, Q, 3)
    # The Q proposals of a point are reprojected as Q points: one (Q x 3) @ (3 x 3) product per view.
    err = reprojection_error_px(P, Xq, xy[:, :, None, :], focal_px)                        # (M, V, Q)
    inlier = used[:, :, None] & (err < outlier_px)
    score = inlier.sum(1) - 1e-6 * np.where(inlier, err, 0.0).sum(1)                      # (M, Q)
    score = np.where(np.isfinite(Xq).all(-1), score, -np.inf)
    chosen = inlier[np.arange(len(used)), :, np.argmax(score, axis=1)]                     # (M, V)
    # Where no pair finds agreement, keep every view rather than nothing.
    return np.where((chosen.sum(1) >= min_views)[:, None], chosen, used)


def solve_views(P, xy, w, focal_px, min_views=2, outlier_px=60.0, normal=None):
    """Robust weighted triangulation, batched over any leading axes.

    P (..., V, 3, 4) normalised projections, xy (..., V, N, 2) normalised image coords (NaN missing),
    w (..., V, N) weights, focal_px (..., V); `normal`, the views' normal matrices if already known.
    The weighted DLT over all views is kept where every view reprojects within `outlier_px`; for the
    other points every pair of views proposes a point, the proposal most views agree with picks the
    inlier views, and the DLT over those is the answer. Returns X (..., N, 3) normalised (NaN where
    fewer than `min_views` views agree) and the views used (..., V, N).
    """
    used = (w > 0) & np.isfinite(xy).all(-1)
    if normal is None:
        normal = normal_matrices(P, xy, w)
    X = solve_normal((normal * used[..., None, None]).sum(-4), used.sum(-2))
    V, N = used.shape[-2:]
    if V > 2:
        err = reprojection_error_px(P, X, xy, focal_px)
        suspect = (used & ~(err < outlier_px)).any(-2) & (used.sum(-2) > 2)          # (..., N)
        if suspect.any():
            # Only the suspect points go through the hypotheses, each as its own batch entry.
            L = int(np.prod(suspect.shape[:-1]))
            l, n = np.nonzero(suspect.reshape(L, N))
            pick = lambda a, tail: np.moveaxis(a.reshape((L, V, N) + tail), 2, 1)[l, n]  # noqa: E731
            normal_s = pick(normal, (4, 4))
            chosen = _consensus_views(P.reshape(L, V, 3, 4)[l], pick(xy, (2,)), normal_s, pick(used, ()),
                                      np.broadcast_to(focal_px, P.shape[:-2]).reshape(L, V)[l],
                                      outlier_px, min_views)                            # (M, V)
            used = used.reshape(L, V, N).copy()
            used[l, :, n] = chosen
            used = used.reshape(suspect.shape[:-1] + (V, N))
            X = X.reshape(L, N, 3)
            X[l, n] = solve_normal((normal_s * chosen[..., None, None]).sum(1), chosen.sum(1))
            X = X.reshape(suspect.shape + (3,))
    X[used.sum(-2) < min_views] = np.nan
    return X, used


def triangulate(cams, points, min_confidence=0.0, min_views=2, outlier_px=60.0):
    """Confidence-weighted multi-view DLT. points (V, N, 3) = (x_px, y_px, confidence), NaN or
    confidence 0 where missing; views below `min_confidence` are left out. Returns X_cm (N, 3), NaN
    where fewer than `min_views` views agree, and the views used (V, N)."""
    xy = undistort(points[..., :2], cams.K, cams.dist)
    w, _ = _weights(points, min_confidence)
    Xn, used = solve_views(cams.P, xy, w, cams.focal_px, min_views, outlier_px)
    return Xn * cams.scale_cm + cams.center_cm, used


def pairwise_median_views(P, xy, used):
    """The paper's rule in normalised coords, batched: every pair of views triangulated (unweighted),
    the per-coordinate median over the pairs that both see the point. P (..., V, 3, 4), xy (..., V, N, 2),
    used (..., V, N) -> X (..., N, 3)."""
    V = used.shape[-2]
    if V < 2:
        return np.full(used.shape[:-2] + (used.shape[-1], 3), np.nan)
    i, j = _pairs(V)
    normal = normal_matrices(P, xy, used.astype(float))
    X = solve_normal(normal[..., i, :, :, :] + normal[..., j, :, :, :],
                     used[..., i, :].astype(int) + used[..., j, :])                     # (..., Q, N, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: joints seen in < 2 views
        return np.nanmedian(X, axis=-3)


def triangulate_pairwise_median(cams, points, min_confidence=0.0):
    """The paper's reconstruction on pixels: every pair of views triangulated, the median taken."""
    xy = undistort(points[..., :2], cams.K, cams.dist)
    _, used = _weights(points, min_confidence)
    return pairwise_median_views(cams.P, xy, used) * cams.scale_cm + cams.center_cm, used
