"""One tick of reconstruction: 2D people from several views -> filtered 3D people.

With identities (the simulator knows who is who) people are triangulated directly; without, they are
associated across views first and tracked across ticks. Joints not triangulated this tick are taken
from earlier ticks, as the MAO-Pose paper does.
"""

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..metrics import VISIBLE_CONFIDENCE
from ..skeleton import J
from . import TRIANGULATION_METHODS
from .association import Tracker, associate
from .filters import OneEuroFilter
from .triangulation import _weights, pairwise_median_views, solve_views, undistort


@dataclass(frozen=True)
class FusionConfig:
    method: str = "dlt"               # dlt (ours) or pairwise-median (the paper's)
    # Detections below this confidence are left out: mostly a backbone's guesses at hidden joints,
    # which pull a point off more than they add (Q counts a joint as seen from the same confidence).
    min_confidence: float = VISIBLE_CONFIDENCE
    outlier_px: float = 60.0          # a view farther than this from the agreed point is an outlier
    filter: bool = True               # One Euro filter on the 3D joints
    min_cutoff_hz: float = 1.5
    beta: float = 0.3
    known_ids: bool = True            # use the detector's identities; else associate geometrically

    def __post_init__(self):
        if self.method not in TRIANGULATION_METHODS:
            raise InputError(f"triangulation method {self.method!r}: "
                             f"expected one of {', '.join(TRIANGULATION_METHODS)}")

    def as_dict(self):
        return asdict(self)


def triangulate_normalized(P, xy, w, focal_px, config):
    """The configured triangulation on normalised coords, batched over leading axes (the training
    environment calls this directly with coords it has undistorted once)."""
    w = np.where(duplicate_views(P)[..., None], 0.0, w)
    if config.method == "dlt":
        return solve_views(P, xy, w, focal_px, outlier_px=config.outlier_px)[0]
    return pairwise_median_views(P, xy, w > 0)


def duplicate_views(P):
    """(..., V) True for a view whose camera is the same as an earlier view's (two cameras on one
    viewpoint): it adds no geometry, and with only the two of them a joint's rays coincide and its
    triangulation is arbitrary along the ray. Only the first of them counts."""
    same = (P[..., :, None, :, :] == P[..., None, :, :, :]).all((-1, -2))   # (..., V, V)
    return np.tril(same, -1).any(-1)


# Without known identities: how long a person no view found is still carried before it is dropped,
# and the joints a cluster of views must triangulate to be a person (of a CNN's clusters on rendered
# mafia views, those of 3-4 joints were 49 cm from anyone on average, those of 5-7 9 cm). Fusing a
# recorded CNN session again (docs/BENCHMARKS.md, "Tracks that end"): 3 s and 5 joints kept 14 people
# a tick for its 7, MPJPE 135.6 mm; 1 s and any cluster 22.8 people, 139.1 mm; every track for ever
# 206 people, 133.7 mm (the Hungarian match of the score finds someone near in a crowd of ghosts)
TRACK_KEPT_S = 3.0
MIN_TRACKED_JOINTS = 5


class Reconstructor:
    def __init__(self, config=FusionConfig(), rate_hz=10.0):
        self.config, self.dt = config, 1.0 / rate_hz
        self.filter = OneEuroFilter(config.min_cutoff_hz, config.beta)
        self.memory = None      # (P, J, 3) last estimate of every joint, filled from earlier ticks
        self.tracker = Tracker(kept_ticks=max(1, round(TRACK_KEPT_S * rate_hz)))
        self.fresh = None       # (P, J) the joints the last tick triangulated (the rest carried)
        self.ids = None         # (P,) each estimated person's identity: the tracks', without known ids

    def update(self, cams, detections, known_ids=None):
        """detections (V, P, J, 3), person index = identity (NaN rows for people a view missed), or,
        without known ids (`known_ids`, else the config's), a list over views of (n_v, J, 3) or the
        (V, C, J, 3) of group_views. Returns (P, J, 3) cm, NaN where never seen."""
        if self.config.known_ids if known_ids is None else known_ids:
            fresh = self.triangulate_people(cams, np.asarray(detections))
            self.ids = np.arange(len(fresh))
        else:
            grouped = detections if isinstance(detections, np.ndarray) else self.group_views(cams, detections)
            X = self.triangulate_people(cams, grouped) if grouped.shape[1] else np.zeros((0, J, 3))
            X = X[np.isfinite(X).all(-1).sum(-1) >= MIN_TRACKED_JOINTS]
            rows, kept = self.tracker.assign(X)
            if self.memory is not None:  # the retired tracks' state goes with them
                self.memory = self.memory[kept]
                self.filter.keep(kept)
            fresh = np.full((len(self.tracker.last), J, 3), np.nan)
            fresh[rows] = X
            self.ids = self.tracker.ids.copy()
        return self.integrate(fresh)

    def integrate(self, fresh):
        """Filter this tick's triangulated joints (..., P, J, 3) and fill the gaps from earlier ticks."""
        if self.config.filter:
            fresh = self.filter(fresh, self.dt)
        self.fresh = np.isfinite(fresh).all(-1)     # (P, J) triangulated this tick
        if self.memory is None or self.memory.shape != fresh.shape:
            grown = np.full(fresh.shape, np.nan)
            if self.memory is not None:
                grown[:len(self.memory)] = self.memory[:len(fresh)]
            self.memory = grown
        self.memory = np.where(np.isfinite(fresh), fresh, self.memory)
        return self.memory.copy()

    def triangulate_people(self, cams, detections):
        V, P = detections.shape[:2]
        points = detections.reshape(V, P * J, 3)
        xy = undistort(points[..., :2], cams.K, cams.dist)
        w, _ = _weights(points, self.config.min_confidence)
        Xn = triangulate_normalized(cams.P, xy, w, cams.focal_px, self.config)
        return (Xn * cams.scale_cm + cams.center_cm).reshape(P, J, 3)

    def group_views(self, cams, people):
        """People of unknown identity, a list over views of (n_v, J, 3) -> (V, C, J, 3): the clusters
        the epipolar association finds across views (NaN where a view has none of a cluster)."""
        people = [np.asarray(p, dtype=float).reshape(-1, J, 3) for p in people]
        xy = [undistort(p[..., :2].reshape(1, -1, 2), cams.K[v:v + 1], cams.dist[v:v + 1]).reshape(-1, J, 2)
              for v, p in enumerate(people)]
        clusters = associate(cams, xy)
        grouped = np.full((len(cams), len(clusters), J, 3), np.nan)
        grouped[..., 2] = 0.0
        for c, members in enumerate(clusters):
            for v, k in members.items():
                grouped[v, c] = people[v][k]
        return grouped
