"""The COCO-18 keypoints of OpenPose and their part affinity fields: the layout the published
Lightweight OpenPose checkpoint predicts, its mapping onto the project's (Panoptic coco19) skeleton,
the network's input, the training targets, and the decoding of heat maps and PAFs into people.
Numpy only: onnxruntime's backend decodes with it and never imports PyTorch.

Targets and peak finding are whole-array numpy; the grouping scores every candidate limb of every
type in one gather from the PAFs, then pairs them type by type (never a loop over pixels).
"""

import numpy as np

from ..skeleton import INDEX, J

COCO18 = ("nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist", "r_hip",
          "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye", "r_ear", "l_ear")
K18 = len(COCO18)
# limbs (keypoint a, keypoint b) and their PAF channels (x, y): the published network's order
LIMBS = np.array([[1, 2], [1, 5], [2, 3], [3, 4], [5, 6], [6, 7], [1, 8], [8, 9], [9, 10], [1, 11], [11, 12],
                  [12, 13], [1, 0], [0, 14], [14, 16], [0, 15], [15, 17], [2, 16], [5, 17]])
LIMB_PAF = np.array([[12, 13], [20, 21], [14, 15], [16, 17], [22, 23], [24, 25], [0, 1], [2, 3], [4, 5], [6, 7],
                     [8, 9], [10, 11], [28, 29], [30, 31], [34, 35], [32, 33], [36, 37], [18, 19], [26, 27]])
# the project's joint j is COCO keypoint TO_COCO[j]; body_center (the pelvis) has none: the hips' mean
TO_COCO = np.array([COCO18.index(name) if name in COCO18 else -1 for name in sorted(INDEX, key=INDEX.get)])
HIPS = (COCO18.index("l_hip"), COCO18.index("r_hip"))

STRIDE = 8              # of the network's maps, in input pixels
SIGMA_PX = 7.0          # heat-map Gaussians, in input pixels (the paper's 7 at 368 px)
PAF_WIDTH_PX = 8.0      # half-width of a limb's field, in input pixels
PEAK_MIN = 0.1          # heat-map peaks below this are not keypoints
PAF_SAMPLES = 10        # points read along a candidate limb
PAF_MIN = 0.05          # a sample's agreement with the limb's direction that counts
PAF_FRACTION = 0.8      # of the samples that must agree
# a person of fewer keypoints is not one, as in the published decoder: most two-keypoint people are
# a split-off limb (7.0 a view of them where 2 were kept, 2.2 at 3), and fusion paired them
MIN_KEYPOINTS = 3


_FROM_COCO = np.array([int(np.flatnonzero(TO_COCO == c)[0]) for c in range(K18)])  # COCO c is joint _FROM_COCO[c]


def to_coco(points):
    """(..., J, k) joints of the project's skeleton -> (..., 18, k) COCO-18 keypoints."""
    return points[..., _FROM_COCO, :]


def from_coco(keypoints):
    """(..., 18, 3) x, y, score -> (..., J, 3) in the project's skeleton (body_center from the hips,
    where both are found; NaN and score 0 where a keypoint is missing)."""
    out = np.full(keypoints.shape[:-2] + (J, 3), np.nan)
    out[..., 2] = 0.0
    out[..., _FROM_COCO, :] = keypoints
    hips = keypoints[..., HIPS, :]
    both = (hips[..., 2] > 0).all(-1)
    out[..., INDEX["body_center"], :2] = np.where(both[..., None], hips[..., :2].mean(-2), np.nan)
    out[..., INDEX["body_center"], 2] = np.where(both, hips[..., 2].min(-1), 0.0)
    return out


def network_input(images_uint8):
    """(B, H, W, 3) RGB uint8 -> (B, 3, H, W) float32 as the published network reads BGR images:
    (pixel - 128) / 256, channels in BGR order; in one pass into the output (a chain of numpy
    operations on the batch cost 4 ms a tick's five images here, this 0.6)."""
    images = np.asarray(images_uint8)
    out = np.empty((images.shape[0], 3) + images.shape[1:3], np.float32)
    np.subtract(images[..., ::-1].transpose(0, 3, 1, 2), np.float32(128.0), out=out, dtype=np.float32)
    out *= np.float32(1 / 256.0)
    return out


def targets(keypoints_px, present, size_px):
    """Training targets at stride 8 for people (P, 18, 2) in input pixels, `present` (P, 18) the
    keypoints to teach: heat maps (19, H, W) (the background last) and PAFs (38, H, W)."""
    w, h = size_px
    H, W = -(-h // STRIDE), -(-w // STRIDE)
    ys, xs = (np.arange(H) * STRIDE + (STRIDE - 1) / 2.0), (np.arange(W) * STRIDE + (STRIDE - 1) / 2.0)
    heat = np.zeros((19, H, W), np.float32)
    pts, ok = keypoints_px.reshape(-1, K18, 2), present.reshape(-1, K18)
    if ok.any():
        d2 = (ys[None, None, :, None] - pts[..., 1, None, None]) ** 2 + \
            (xs[None, None, None] - pts[..., 0, None, None]) ** 2
        g = np.exp(-d2 / (2 * SIGMA_PX ** 2)) * ok[..., None, None]                   # (P, 18, H, W)
        heat[:K18] = g.max(0)
    heat[K18] = 1.0 - heat[:K18].max(0)
    paf = np.zeros((38, H, W), np.float32)
    a, b = pts[:, LIMBS[:, 0]], pts[:, LIMBS[:, 1]]                                     # (P, L, 2)
    limb_ok = ok[:, LIMBS[:, 0]] & ok[:, LIMBS[:, 1]]
    vec = b - a
    length = np.linalg.norm(vec, axis=-1)
    limb_ok &= length > 1.0
    unit = vec / np.maximum(length, 1e-6)[..., None]
    gx, gy = xs[None, None, None, :] - a[..., 0, None, None], ys[None, None, :, None] - a[..., 1, None, None]
    along = gx * unit[..., 0, None, None] + gy * unit[..., 1, None, None]            # (P, L, H, W)
    across = np.abs(gx * unit[..., 1, None, None] - gy * unit[..., 0, None, None])
    on = (along >= -PAF_WIDTH_PX / 2) & (along <= length[..., None, None] + PAF_WIDTH_PX / 2) & \
        (across <= PAF_WIDTH_PX) & limb_ok[..., None, None]
    count = on.sum(0)                                                                   # (L, H, W)
    field = (on[..., None] * unit[:, :, None, None, :]).sum(0)                          # (L, H, W, 2)
    field /= np.maximum(count, 1)[..., None]
    paf[LIMB_PAF[:, 0]] = field[..., 0]
    paf[LIMB_PAF[:, 1]] = field[..., 1]
    return heat, paf


def peaks(heatmaps):
    """Keypoint candidates of heat maps (19, H, W) at stride 8: a list per COCO keypoint of (n, 3)
    x_px, y_px (input pixels, refined between cells by a Gaussian through the neighbours), score."""
    hm = heatmaps[:K18]
    padded = np.pad(hm, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    centre = padded[:, 1:-1, 1:-1]
    left, right = padded[:, 1:-1, :-2], padded[:, 1:-1, 2:]
    up, down = padded[:, :-2, 1:-1], padded[:, 2:, 1:-1]
    is_peak = (centre > PEAK_MIN) & (centre >= left) & (centre > right) & (centre >= up) & (centre > down)
    c, y, x = np.nonzero(is_peak)
    val = centre[c, y, x]

    def offset(lo, hi):
        """The peak of a Gaussian through the three log values: exact for the targets' Gaussians, and
        stable (a flat-topped raw parabola turns float noise into shifts)."""
        lo, hi = np.where(np.isfinite(lo), lo, val), np.where(np.isfinite(hi), hi, val)
        ln_lo, ln_c, ln_hi = (np.log(np.maximum(v, 1e-4)) for v in (lo, val, hi))
        curve = ln_lo - 2 * ln_c + ln_hi
        return np.where(curve < 0, np.clip(0.5 * (ln_lo - ln_hi) / np.where(curve < 0, curve, -1.0), -0.5, 0.5), 0.0)

    dx = offset(left[c, y, x], right[c, y, x])
    dy = offset(up[c, y, x], down[c, y, x])
    px = (x + dx) * STRIDE + (STRIDE - 1) / 2.0
    py = (y + dy) * STRIDE + (STRIDE - 1) / 2.0
    found = np.stack([px, py, val], -1)
    return [found[c == k] for k in range(K18)]


def _limb_scores(pafs, candidates):
    """Every candidate limb of every limb type at once (the types' pairs concatenated: one gather
    from the PAFs for the whole image, not one per type). Returns, per limb type, the (n, m) scores
    of each candidate of one end with each of the other, and whether enough of its samples agree."""
    H, W = pafs.shape[1:]
    counts = np.array([len(c) for c in candidates])
    n, m = counts[LIMBS[:, 0]], counts[LIMBS[:, 1]]                               # (L,) candidates of each end
    ends = np.concatenate([[0], np.cumsum(n * m)])
    limb = np.repeat(np.arange(len(LIMBS)), n * m)                                 # (N,) each pair's limb type
    local = np.arange(ends[-1]) - ends[limb]
    i, j = local // np.maximum(m[limb], 1), local % np.maximum(m[limb], 1)         # its candidates of each end
    xy = np.concatenate([c[:, :2] for c in candidates])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])                          # keypoint -> its first row
    a, b = xy[first[LIMBS[limb, 0]] + i], xy[first[LIMBS[limb, 1]] + j]           # (N, 2)
    vec = b - a
    length = np.linalg.norm(vec, axis=-1)
    unit = vec / np.maximum(length, 1e-6)[:, None]
    t = np.linspace(0.0, 1.0, PAF_SAMPLES)
    # the samples' cells, x and y apart: (N, S) arrays, not an (N, S, 2) one and its slices
    cx, cy = (np.clip(np.rint((a[:, c, None] + vec[:, c, None] * t - (STRIDE - 1) / 2.0) / STRIDE), 0, size - 1)
              .astype(np.intp) for c, size in ((0, W), (1, H)))
    cell = cy * W + cx                                                             # (N, S) flat, one channel
    x_channel, y_channel = (LIMB_PAF[limb, c, None] * (H * W) for c in (0, 1))
    flat = pafs.reshape(-1)
    agree = flat[x_channel + cell] * unit[:, :1] + flat[y_channel + cell] * unit[:, 1:]  # (N, S)
    score = agree.mean(-1)
    good = ((agree > PAF_MIN).mean(-1) >= PAF_FRACTION) & (length > 0)
    return [(score[s:e].reshape(rows, cols), good[s:e].reshape(rows, cols))
            for s, e, rows, cols in zip(ends[:-1], ends[1:], n, m)]


def group(heatmaps, pafs, max_people=32):
    """People (n, 18, 3) x_px, y_px, score (NaN, 0 where missing) from one image's heat maps and
    PAFs: each limb type paired greedily by PAF score (one candidate of each end per limb), the
    limbs joined into people where they share a keypoint. The pairing walks Python lists: a few
    hundred small steps an image, each cheaper on a list than on a numpy scalar."""
    candidates = peaks(heatmaps)
    owner = [[-1] * len(c) for c in candidates]          # candidate -> person
    people = []                                          # per person: [18] candidate index or -1
    for (ka, kb), (score, good) in zip(LIMBS, _limb_scores(pafs, candidates)):
        if not good.any():
            continue
        cols = score.shape[1]
        order = np.argsort(-np.where(good, score, -np.inf), axis=None)[:int(good.sum())]
        used_a, used_b = set(), set()
        for i, j in zip((order // cols).tolist(), (order % cols).tolist()):
            if i in used_a or j in used_b:
                continue
            used_a.add(i), used_b.add(j)
            pa, pb = owner[ka][i], owner[kb][j]
            if pa < 0 and pb < 0:
                if len(people) >= max_people:
                    continue
                people.append([-1] * K18)
                pa = pb = len(people) - 1
            elif pa < 0:
                pa = pb
            elif pb < 0:
                pb = pa
            elif pa != pb:  # two partial people joined by this limb: merge where they do not clash
                if any(x >= 0 and y >= 0 for x, y in zip(people[pa], people[pb])):
                    continue
                people[pa] = [max(x, y) for x, y in zip(people[pa], people[pb])]
                owner = [[pa if o == pb else o for o in row] for row in owner]
                people[pb] = [-1] * K18
            people[pa][ka], people[pa][kb] = i, j
            owner[ka][i] = owner[kb][j] = pa
    kept = np.array([p for p in people if sum(k >= 0 for k in p) >= MIN_KEYPOINTS], dtype=int).reshape(-1, K18)
    out = np.full(kept.shape + (3,), np.nan)
    out[..., 2] = 0.0
    for k in range(K18):  # each keypoint's candidates, into the people that have one
        has = kept[:, k] >= 0
        out[has, k] = candidates[k][kept[has, k]]
    return out
