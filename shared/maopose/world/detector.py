"""Projection with the real K, R, t and distortion, and the simulated 2D pose detector.

The detector is a model of what real 2D backbones do at 1080p: a few pixels of noise on visible
joints, hidden joints guessed far off with lower confidence (or missed), occasional confident
mistakes (a left/right swap, a joint snapped to a wrong place), and a person missed altogether when
most of the body is hidden. Noise is drawn from a generator seeded by (seed, tick, viewpoint), so the
same viewpoint at the same tick sees the same thing in any process.

By default every mistake is drawn afresh each tick. A real backbone's mistakes come from what the image
shows, so they last while the view and the pose last: `error_hold_ticks` keeps each joint's mistakes
(which happen, where they land, a hidden joint's guess) on one viewpoint for that many ticks, each joint
changing at its own seeded phase, while the few pixels of noise on visible joints stay fresh.
"""

from dataclasses import asdict, dataclass

import numpy as np
# at import, not on first use: numpy loads its random module lazily, 14 ms a backbone's first tick paid
from numpy.random import default_rng

from ..errors import InputError
from ..skeleton import FLIP, INDEX, J

# Relative 2D error per joint: real backbones place wrists, ankles and ears worse than shoulders.
JOINT_NOISE_SCALE = np.ones(J)
JOINT_NOISE_SCALE[[INDEX[n] for n in ("l_wrist", "r_wrist", "l_ankle", "r_ankle")]] = 1.6
JOINT_NOISE_SCALE[[INDEX[n] for n in ("l_elbow", "r_elbow", "l_knee", "r_knee", "l_ear", "r_ear")]] = 1.25
JOINT_NOISE_SCALE[[INDEX[n] for n in ("nose", "l_eye", "r_eye")]] = 0.7


DETECTOR_HELP = ("change the simulated detector, e.g. hidden_sigma_px=60,hidden_miss_prob=0.2 or error_hold_ticks=10 "
                 "(a range as LO:HI; the keys are DetectorConfig's)")


@dataclass(frozen=True)
class DetectorConfig:
    visible_sigma_px: float = 10.0       # noise on visible joints, px at 1080 lines (scaled with image height)
    # Hidden joints: a top-down backbone reports every joint of a person it finds, and where a joint is
    # hidden it guesses (often at the occluder's joint). These two are fitted to the paper's Random and
    # AngleSpread figures on real Panoptic (docs/BENCHMARKS.md, "Fitting the detector to the paper's
    # baselines").
    hidden_miss_prob: float = 0.0        # a hidden joint is not reported
    hidden_sigma_px: float = 150.0       # otherwise it is reported this far off ...
    hidden_confidence: tuple = (0.2, 0.8)    # ... with a confidence drawn from this range
    visible_confidence: tuple = (0.6, 1.0)
    outlier_prob: float = 0.08           # a visible joint placed confidently at a wrong spot
    outlier_px: tuple = (25.0, 80.0)     # how far off such a mistake lands, px at 1080 lines
    swap_prob: float = 0.04              # a person's left and right confused, confidently
    person_miss_hidden_fraction: float = 0.7   # a person whose valid joints are this hidden is missed
    min_visible_joints: int = 4          # and one with fewer joints in the image is missed too
    error_hold_ticks: int = 1            # ticks a joint's mistakes last on one viewpoint (1: fresh every tick)

    def as_dict(self):
        return asdict(self)

    @classmethod
    def from_overrides(cls, spec):
        """The default detector with `KEY=VALUE,...` changed (`maopose eval --detector`); a range is
        `LO:HI`, e.g. `hidden_sigma_px=60,hidden_miss_prob=0.2,hidden_confidence=0.3:0.9`."""
        defaults = cls().as_dict()
        changes = {}
        for item in filter(None, (spec or "").split(",")):
            key, sep, value = item.partition("=")
            if not sep or key not in defaults:
                raise InputError(f"--detector {item!r}: expected KEY=VALUE with KEY one of {', '.join(defaults)}")
            is_range = isinstance(defaults[key], tuple)
            kind = type(defaults[key][0] if is_range else defaults[key])
            try:
                parts = tuple(kind(v) for v in value.split(":"))
            except ValueError:
                parts = ()
            if len(parts) != (2 if is_range else 1) or min(parts) < 0:
                raise InputError(f"--detector {item!r}: expected {'LO:HI, two' if is_range else 'one'} "
                                 f"{'integer' if kind is int else 'number'}{'s' if is_range else ''} >= 0")
            changes[key] = parts if is_range else parts[0]
        return cls(**changes)


def view_rng(seed, tick, viewpoint, stream=0):
    """The generator of what `viewpoint` detects at `tick` in the world of `seed` (any process)."""
    return default_rng([int(seed), int(tick), int(viewpoint), int(stream)])


HELD_DRAWS = slice(1, 7)   # uniform draws of mistakes: outliers, hidden joints' guesses, swaps (not draw 0,
                           # a visible joint's confidence)
HELD_GAUSS = slice(2, 4)   # a hidden joint's guessed offset (not the visible joints' noise)
_PHASE_STREAM, _HELD_STREAM = 2, 3


def _view_draws(seed, tick, viewpoints, shape, stream=0):
    """Uniform (V, *shape, 8) and normal (V, *shape, 4) draws, one pair of streams per viewpoint."""
    return (np.stack([view_rng(seed, tick, v, stream).random((*shape, 8)) for v in viewpoints]),
            np.stack([view_rng(seed, tick, v, stream + 1).standard_normal((*shape, 4)) for v in viewpoints]))


def _draws(seed, tick, viewpoints, shape, hold_ticks):
    """The detector's draws at `tick`; with hold_ticks > 1 the mistakes' draws come from a block of
    ticks that starts at each joint's seeded phase, so a viewpoint keeps them that long and its joints
    do not all change at once."""
    draws, gauss = _view_draws(seed, tick, viewpoints, shape)
    if hold_ticks > 1:
        block = tick // hold_ticks
        phase = np.stack([view_rng(seed, 0, v, _PHASE_STREAM).random(shape) for v in viewpoints])
        later = ((tick % hold_ticks) / hold_ticks + phase >= 1)[..., None]   # this joint's next block began
        (d0, g0), (d1, g1) = (_view_draws(seed, b, viewpoints, shape, _HELD_STREAM) for b in (block, block + 1))
        draws[..., HELD_DRAWS] = np.where(later, d1, d0)[..., HELD_DRAWS]
        gauss[..., HELD_GAUSS] = np.where(later, g1, g0)[..., HELD_GAUSS]
    return draws, gauss


def project(points_cm, K, dist, R, t):
    """Pixel positions (..., V, N, 2) and depths (..., V, N) of points (N, 3) in V cameras.

    OpenCV's model (k1, k2, p1, p2, k3), as Panoptic's `distCoef`; written out so that all cameras
    project in one batched call (cv2.projectPoints takes one camera at a time).
    """
    cam = np.einsum("vij,nj->vni", R, points_cm) + t[:, None, :]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = cam[..., 0] / z
        yn = cam[..., 1] / z
    k1, k2, p1, p2, k3 = (dist[:, i, None] for i in range(5))
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    u = K[:, 0, 0, None] * xd + K[:, 0, 1, None] * yd + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * yd + K[:, 1, 2, None]
    return np.stack([u, v], -1), z, np.sqrt(r2)


def in_image(uv, z, radius_norm, K, resolution):
    """Inside the image and in front of the camera, and within the field where the distortion model
    is monotonic (outside it a point far off-screen can fold back inside)."""
    w, h = resolution[:, 0, None], resolution[:, 1, None]
    corner = np.hypot(np.maximum(K[:, 0, 2], w[:, 0] - K[:, 0, 2]) / K[:, 0, 0],
                      np.maximum(K[:, 1, 2], h[:, 0] - K[:, 1, 2]) / K[:, 1, 1])
    return ((z > 1.0) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
            & (radius_norm < 1.15 * corner[:, None]))


def detect(uv, seen, in_view, valid, resolution, seed, tick, viewpoints, config=DetectorConfig()):
    """Simulated 2D detections (V, P, J, 3) = (x_px, y_px, confidence); x, y NaN and confidence 0
    where nothing is reported.

    uv (V, P, J, 2) true projections; seen (V, P, J) in the image and not occluded; in_view (V, P, J)
    in the image; valid (P, J) joints that exist; the noise is that of `viewpoints` (V,) at `tick` in
    the world of `seed`.
    """
    V, P, J, _ = uv.shape
    scale = (resolution[:, 1] / 1080.0)[:, None, None]
    out = np.full((V, P, J, 3), np.nan)
    out[..., 2] = 0.0
    if P == 0:
        return out
    draws, gauss = _draws(seed, tick, viewpoints, (P, J), config.error_hold_ticks)
    visible = seen & valid
    hidden = in_view & ~seen & valid

    c_lo, c_hi = config.visible_confidence
    conf = np.where(visible, c_lo + (c_hi - c_lo) * draws[..., 0], 0.0)
    offset = gauss[..., :2] * (config.visible_sigma_px * JOINT_NOISE_SCALE[:, None]) * scale[..., None]
    # Confident mistakes on visible joints: land somewhere wrong, confidence unchanged.
    wrong = visible & (draws[..., 1] < config.outlier_prob)
    o_lo, o_hi = config.outlier_px
    angle = 2 * np.pi * draws[..., 2]
    far = (o_lo + (o_hi - o_lo) * draws[..., 3])[..., None] * scale[..., None]
    offset = np.where(wrong[..., None], far * np.stack([np.cos(angle), np.sin(angle)], -1), offset)
    # Hidden joints: missed, or reported far off with low confidence.
    guessed = hidden & (draws[..., 4] >= config.hidden_miss_prob)
    h_lo, h_hi = config.hidden_confidence
    conf = np.where(guessed, h_lo + (h_hi - h_lo) * draws[..., 5], conf)
    offset = np.where(guessed[..., None], gauss[..., 2:] * config.hidden_sigma_px * scale[..., None], offset)
    reported = visible | guessed

    xy = uv + offset
    # Left/right swaps of whole people, as a backbone confused by a back view does.
    swap = draws[:, :, 0, 6] < config.swap_prob
    xy = np.where(swap[:, :, None, None], xy[:, :, FLIP], xy)
    conf = np.where(swap[:, :, None], conf[:, :, FLIP], conf)
    reported = np.where(swap[:, :, None], reported[:, :, FLIP], reported)

    # Whole-person misses: mostly hidden, or too little of the body in the image.
    n_valid = np.maximum(valid.sum(-1), 1)
    hidden_fraction = 1 - visible.sum(-1) / n_valid
    person_seen = (hidden_fraction < config.person_miss_hidden_fraction) & (
        (in_view & valid).sum(-1) >= config.min_visible_joints)
    reported &= person_seen[..., None]

    out[..., :2] = np.where(reported[..., None], xy, np.nan)
    out[..., 2] = np.where(reported, conf, 0.0)
    return out
