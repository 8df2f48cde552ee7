"""C3: what the last fused 3D people say each viewpoint of the dome would see (beyond the paper).

The paper's agent knows only its own view (B_i, U_i); a camera that lost a person, or one that a
walker left, has nothing in its state that says where to go. The system already holds the last
fused 3D people at every tick: C3 maps, in the agent's local frame like C2, the share of those
people's key points that a camera at the viewpoints of each bin would see, inside its image and not
behind another person.

The estimate's people are the occluders, each one vertical capsule from its lowest to its highest
fused joint (the estimate has no limbs' thickness to trust): the segment distances of the V x 7P
rays that pass near one of the P, for many scenes in one pass.
"""

import warnings

import numpy as np

from ..skeleton import INDEX
from ..world.detector import in_image, project
from ..world.sight import segment_distance

KEY_JOINTS = np.array([INDEX[n] for n in ("nose", "neck", "body_center", "l_wrist", "r_wrist",
                                          "l_ankle", "r_ankle")])
PERSON_RADIUS_CM = 20.0   # a standing adult's half width at the shoulders
VERTICAL = 1              # y is vertical in Panoptic's frame


def viewpoint_sight(dome, people_cm):
    """(..., V) the share of the fused people's key points (..., P, J, 3 cm; NaN where not estimated;
    leading dims: scenes apart, each its own people) that a camera at each of the dome's viewpoints
    would see; 0 everywhere in a scene where no one is estimated."""
    people = np.asarray(people_cm, np.float64)
    lead = people.shape[:-3]
    people = people.reshape((-1,) + people.shape[-3:])                      # (B, P, J, 3)
    B, P = people.shape[:2]
    V, k = dome.size, len(KEY_JOINTS)
    pts = people[:, :, KEY_JOINTS]                                          # (B, P, k, 3)
    known = np.isfinite(pts).all(-1)
    flat = np.where(known[..., None], pts, 0.0).reshape(-1, 3)
    uv, z, rn = project(flat, dome.K, dome.dist, dome.R, dome.t)
    inside = (in_image(uv, z, rn, dome.K, dome.resolution) & known.ravel()).reshape(V, B, P * k)

    # each person a vertical capsule from its lowest to its highest fused joint, round their mean
    # (a person with no key point estimated hides nothing; NaN: no ray comes nearer than the radius)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the mean and extremes of a person not estimated
        low = np.where(known.any(-1)[..., None], np.nanmean(people, axis=2), np.nan)   # (B, P, 3)
        high = low.copy()
        low[..., VERTICAL] = np.nanmin(people[..., VERTICAL], 2)
        high[..., VERTICAL] = np.nanmax(people[..., VERTICAL], 2)
    hidden = _hidden(dome.positions, flat.reshape(B, P * k, 3), low, high, k)    # (V, B, P k)
    share = (inside & ~hidden).sum(-1) / np.maximum(known.reshape(B, -1).sum(-1), 1)
    return share.T.astype(np.float32).reshape(lead + (V,))


def _hidden(cameras_cm, points_cm, low_cm, high_cm, per_person):
    """(V, B, n) True where the segment from camera v to point (b, i) passes within PERSON_RADIUS_CM
    of another person's capsule [low, high] (B, P, 3; point i belongs to person i // per_person,
    whom it never hides). The exact 3D test runs only on the rays whose floor shadow comes within
    the radius of a capsule's axis: projecting onto the floor shortens every distance, so a shadow
    that misses the axis misses the capsule. About a tenth of the triples pass: 3x faster than the
    exact test on all of them, and the same answer (tests/test_policy.py)."""
    V, (B, n), P = len(cameras_cm), points_cm.shape[:2], low_cm.shape[1]
    # the floor shadows as directions from each camera (x, z first; float32: a cull, its margin far
    # above the rounding): a shadow within r of an axis L away turns from it by asin(r / L) at most
    cam = cameras_cm[:, [0, 2]].T.astype(np.float32)[:, :, None, None]        # (2, V, 1, 1)
    ray = points_cm[..., [0, 2]].transpose(2, 0, 1).astype(np.float32)[:, None] - cam      # (2, V, B, n)
    ray /= np.sqrt(ray[0] ** 2 + ray[1] ** 2)
    to_axis = low_cm[..., [0, 2]].transpose(2, 0, 1).astype(np.float32)[:, None] - cam     # (2, V, B, P)
    length = np.sqrt(to_axis[0] ** 2 + to_axis[1] ** 2)
    to_axis /= length
    reach = PERSON_RADIUS_CM + 1.0                                               # a margin over the floats
    with np.errstate(invalid="ignore"):          # NaN: a person not estimated, whom nothing passes
        cos_max = np.where(length <= reach, -2.0, np.sqrt(np.maximum(1.0 - (reach / length) ** 2, 0.0)))
    near = (ray[0, :, :, None] * to_axis[0, ..., None] + ray[1, :, :, None] * to_axis[1, ..., None]
            >= cos_max[..., None])                                               # (V, B, P, n)
    near &= np.arange(P)[:, None] != np.repeat(np.arange(P), per_person)       # not its own person
    v, b, p, i = np.unravel_index(np.flatnonzero(near), near.shape)              # 0.7 of np.nonzero's time
    # float32 with xyz first, as sight.py's; gathered by flat index (0.8 of 2-D indexing's time)
    cams, pts = (np.ascontiguousarray(a.reshape(-1, 3).T, np.float32) for a in (cameras_cm, points_cm))
    ends = [np.ascontiguousarray(a.reshape(-1, 3).T, np.float32) for a in (low_cm, high_cm)]
    axis = b * P + p
    d = segment_distance(cams[:, v], pts[:, b * n + i], ends[0][:, axis], ends[1][:, axis])
    hidden = np.zeros((V, B, n), bool)
    through = d < PERSON_RADIUS_CM
    hidden[v[through], b[through], i[through]] = True
    return hidden


def local_c3(dome, sight, viewpoints):
    """C3 (..., N, h, w) for cameras at `viewpoints` (..., N): the mean of `sight` (..., V) over the
    viewpoints of each bin of each camera's local frame (0 in a bin with none, as C2 says)."""
    local_bins, local_c2 = dome.local_bins()
    viewpoints = np.asarray(viewpoints)
    sight = np.asarray(sight, np.float32).reshape(-1, 1, dome.size)
    cams = viewpoints.reshape(sight.shape[0], -1)                               # (B, N)
    B, N = cams.shape
    hw = dome.grid_h * dome.grid_w
    index = np.arange(B * N)[:, None] * hw + local_bins[cams.ravel()]           # (B N, V)
    sums = np.bincount(index.ravel(), np.broadcast_to(sight, (B, N, dome.size)).ravel(), minlength=B * N * hw)
    c3 = sums.reshape(B, N, dome.grid_h, dome.grid_w) / np.maximum(local_c2[cams], 1)
    return c3.astype(np.float32).reshape(viewpoints.shape + (dome.grid_h, dome.grid_w))
