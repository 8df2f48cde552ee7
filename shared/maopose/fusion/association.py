"""Cross-view association of 2D people when the detector gives no identities, and 3D tracking.

Views are matched by symmetric epipolar distance in pixels, averaged over the joints both views
report; people are gathered view by view into clusters with the Hungarian algorithm. Reconstructed
people are kept as tracks across ticks, matched by mean joint distance.
"""

import numpy as np

from ..metrics import assign
from ..skeleton import J

MAX_EPIPOLAR_PX = 25.0
MIN_SHARED_JOINTS = 3
MAX_TRACK_JUMP_CM = 60.0


def _skew(v):
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def epipolar_cost(cams, xy_a, xy_b, a, b):
    """(n_a, n_b) mean symmetric epipolar distance (px) between people of views a and b.

    xy_* (n, J, 2) normalised undistorted coords, NaN where missing; inf where too few joints are shared.
    """
    R = cams.R[b] @ cams.R[a].T
    t = cams.t[b] - R @ cams.t[a]
    E = _skew(t) @ R
    ha = np.concatenate([xy_a, np.ones(xy_a.shape[:-1] + (1,))], -1)[:, None]   # (n_a, 1, J, 3)
    hb = np.concatenate([xy_b, np.ones(xy_b.shape[:-1] + (1,))], -1)[None]      # (1, n_b, J, 3)
    line_b = ha @ E.T              # epipolar lines in b of a's points
    line_a = hb @ E                # and in a of b's points
    residual = np.abs((hb * line_b).sum(-1))
    d_b = residual / np.linalg.norm(line_b[..., :2], axis=-1) * cams.focal_px[b]
    d_a = residual / np.linalg.norm(line_a[..., :2], axis=-1) * cams.focal_px[a]
    d = 0.5 * (d_a + d_b)
    shared = np.isfinite(d)
    cost = np.where(shared, d, 0.0).sum(-1) / np.maximum(shared.sum(-1), 1)
    return np.where(shared.sum(-1) >= MIN_SHARED_JOINTS, cost, np.inf)


def associate(cams, people_xy):
    """Group people across views. people_xy: list over views of (n_v, J, 2) normalised coords.

    Returns a list of clusters, each a dict {view: person index}, keeping those seen in >= 2 views.
    """
    clusters = []
    for v, xy_v in enumerate(people_xy):
        if len(xy_v) == 0:
            continue
        if clusters:
            cost = np.full((len(clusters), len(xy_v)), np.inf)
            by_view = {}
            for c, members in enumerate(clusters):
                parts = []
                for u, k in members.items():
                    if u not in by_view:
                        by_view[u] = epipolar_cost(cams, people_xy[u], xy_v, u, v)
                    parts.append(by_view[u][k])
                cost[c] = np.mean(parts, axis=0)
            taken = set()
            for r, k in zip(*assign(cost, MAX_EPIPOLAR_PX)):
                clusters[r][v] = k
                taken.add(k)
            clusters += [{v: k} for k in range(len(xy_v)) if k not in taken]
        else:
            clusters = [{v: k} for k in range(len(xy_v))]
    return [c for c in clusters if len(c) >= 2]


class Tracker:
    """Keeps identities of reconstructed people across ticks (Hungarian on mean joint distance). A
    track matched on two ticks or more is retired when no one matched it for `kept_ticks` ticks (a
    person who left); one matched once, when the next tick does not match it (most are clusters of
    a backbone's fragments that no later tick repeats: kept for ever, a CNN's made 285 tracks of 7
    people in 30 s)."""

    def __init__(self, kept_ticks=30):
        self.kept_ticks = kept_ticks
        self.last = np.zeros((0, J, 3))            # (tracks, J, 3) last known joints of every track
        self.ids = np.zeros(0, dtype=np.int64)     # (tracks,) each track's identity, never reused
        self.missed = np.zeros(0, dtype=np.int64)  # (tracks,) ticks since it was last matched
        self.hits = np.zeros(0, dtype=np.int64)    # (tracks,) ticks it was matched on
        self.next_id = 0

    def assign(self, people_cm):
        """Rows of the tracks for each person (M, J, 3), new tracks for those no track matches, and
        the rows of the earlier tracks that are kept, in order (the rest retired): the caller keeps
        its per-track state to the same rows."""
        kept = np.flatnonzero(self.missed < np.where(self.hits >= 2, self.kept_ticks, 1))
        self.last, self.ids, self.hits = self.last[kept], self.ids[kept], self.hits[kept]
        self.missed = self.missed[kept] + 1
        M = len(people_cm)
        rows = np.full(M, -1)
        if len(self.last) and M:
            d = np.linalg.norm(people_cm[:, None] - self.last[None], axis=-1)       # (M, T, J)
            ok = np.isfinite(d)
            cost = np.where(ok, d, 0).sum(-1) / np.maximum(ok.sum(-1), 1)
            cost = np.where(ok.any(-1), cost, np.inf)
            matched, cols = assign(cost, MAX_TRACK_JUMP_CM)
            rows[matched] = cols
        n_tracks = len(self.last)
        new = rows < 0
        rows[new] = n_tracks + np.arange(new.sum())
        last = np.full((n_tracks + new.sum(), J, 3), np.nan)
        last[:n_tracks] = self.last
        fresh = np.isfinite(people_cm)
        last[rows] = np.where(fresh, people_cm, last[rows])
        self.last = last
        self.ids = np.concatenate([self.ids, self.next_id + np.arange(new.sum())])
        self.next_id += int(new.sum())
        self.missed = np.concatenate([self.missed, np.zeros(new.sum(), dtype=np.int64)])
        self.hits = np.concatenate([self.hits, np.zeros(new.sum(), dtype=np.int64)])
        self.missed[rows] = 0
        self.hits[rows] += 1
        return rows, kept
