"""Projection with the real K, R, t and distortion, and the simulated 2D pose detector.

The detector is a model of what a 2D backbone does, fitted to the project's CNN backbone on rendered
views (`maopose fit-detector`, models/detector-fitted.json, the default): a few pixels of noise on
visible joints, hidden joints guessed far off with lower confidence (or missed), occasional confident
mistakes (a left/right swap, a joint snapped to a wrong place), and a person missed altogether when
most of the body is hidden or too small. How large the noise is and how often mistakes happen depend
on what the view shows: the camera's elevation above the person, the person's height in pixels,
whether the person faces the camera, and how much of the body is hidden.

A backbone's mistakes come from the image, so they last while the view and the pose last: which
mistakes happen, where they land and a hidden joint's guess are drawn from a hash of the viewpoint,
the person, the joint and where the joint lies in the image, in cells of `error_hold_px` (each joint's
grid at its own seeded offset), so they change when the camera moves or the joint moves that far in
the image, not with the clock. The few pixels of noise on visible joints are a mix of such a held part
(`noise_hold`, in cells of `noise_hold_px`) and a fresh one drawn from a generator seeded by (seed, tick, viewpoint). Either way the
same viewpoint at the same tick sees the same thing in any process.
"""

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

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

FITTED = Path(__file__).resolve().parents[3] / "models" / "detector-fitted.json"

DETECTOR_HELP = ("change the simulated detector, e.g. hidden_sigma_px=60,hidden_miss_prob=0.2 or error_hold_px=80 "
                 "(a range or table as A:B:...; the keys are DetectorConfig's; the default is the fitted "
                 "models/detector-fitted.json)")

# Where the view effects are tabulated (multipliers interpolated linearly between knots, held beyond)
ELEVATION_KNOTS_DEG = (-10.0, 15.0, 35.0, 55.0, 80.0)   # of the camera above the person's centre
HEIGHT_KNOTS_PX = (150.0, 300.0, 500.0, 800.0)          # the person's height in the image, at 1080 lines
FACING_KNOTS = (-1.0, 0.0, 1.0)                         # cos of the person's facing to the camera: back, side, front
HIDDEN_KNOTS = (0.0, 0.25, 0.5, 0.75)                   # the share of the person's joints hidden


@dataclass(frozen=True)
class DetectorConfig:
    visible_sigma_px: float = 10.0       # noise on visible joints, px at 1080 lines (scaled with image height)
    hidden_miss_prob: float = 0.0        # a hidden joint is not reported
    hidden_sigma_px: float = 150.0       # otherwise it is reported this far off ...
    hidden_confidence: tuple = (0.2, 0.8)    # ... with a confidence drawn from this range
    visible_confidence: tuple = (0.6, 1.0)
    outlier_prob: float = 0.08           # a visible joint placed confidently at a wrong spot
    outlier_px: tuple = (25.0, 80.0)     # how far off such a mistake lands, px at 1080 lines
    swap_prob: float = 0.04              # a person's left and right confused, confidently
    person_miss_hidden_fraction: float = 0.7   # a person whose valid joints are this hidden is missed
    min_visible_joints: int = 4          # and one with fewer joints in the image is missed too
    person_miss_prob: float = 0.0        # and otherwise one is missed this often
    # Effects of the view: multipliers of the visible joints' noise (sigma_*), of the outlier and
    # person-miss probabilities (outlier_*, miss_*) and of the swap probability (swap_by_facing), at
    # the knots above
    sigma_by_elevation: tuple = (1.0,) * len(ELEVATION_KNOTS_DEG)
    outlier_by_elevation: tuple = (1.0,) * len(ELEVATION_KNOTS_DEG)
    sigma_by_height: tuple = (1.0,) * len(HEIGHT_KNOTS_PX)
    outlier_by_height: tuple = (1.0,) * len(HEIGHT_KNOTS_PX)
    miss_by_elevation: tuple = (1.0,) * len(ELEVATION_KNOTS_DEG)
    miss_by_height: tuple = (1.0,) * len(HEIGHT_KNOTS_PX)
    miss_by_hidden: tuple = (1.0,) * len(HIDDEN_KNOTS)
    sigma_by_facing: tuple = (1.0,) * len(FACING_KNOTS)
    outlier_by_facing: tuple = (1.0,) * len(FACING_KNOTS)
    swap_by_facing: tuple = (1.0,) * len(FACING_KNOTS)
    outlier_by_hidden: tuple = (1.0,) * len(HIDDEN_KNOTS)
    error_hold_px: float = 0.0           # a joint's mistakes last until it moves this far in the image (0: fresh each tick)
    noise_hold: float = 0.0              # share of the visible joints' noise variance that lasts ...
    noise_hold_px: float = 0.0           # ... until the joint moves this far in the image

    def as_dict(self):
        return asdict(self)

    @classmethod
    def fitted(cls, path=None):
        """The detector fitted to the CNN backbone (`maopose fit-detector`), or to `path`'s."""
        path = Path(path or FITTED)
        try:
            values = json.loads(path.read_text())["config"]
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{path}: not a fitted detector config ({type(e).__name__}: {e}); expected the "
                             f"JSON `maopose fit-detector` writes") from None

    @classmethod
    def from_overrides(cls, spec, base=None):
        """The fitted detector (or `base`) with `KEY=VALUE,...` changed (`maopose eval --detector`); a
        range or a table is `A:B:...`, e.g. `hidden_sigma_px=60,hidden_confidence=0.3:0.9`."""
        base = base or default_detector()
        defaults = base.as_dict()
        changes = {}
        for item in filter(None, (spec or "").split(",")):
            key, sep, value = item.partition("=")
            if not sep or key not in defaults:
                raise InputError(f"--detector {item!r}: expected KEY=VALUE with KEY one of {', '.join(defaults)}")
            is_table = isinstance(defaults[key], tuple)
            kind = type(defaults[key][0] if is_table else defaults[key])
            try:
                parts = tuple(kind(v) for v in value.split(":"))
            except ValueError:
                parts = ()
            n = len(defaults[key]) if is_table else 1
            if len(parts) != n or min(parts) < 0:
                what = "integer" if kind is int else "number"
                raise InputError(f"--detector {item!r}: expected " + (f"{n} {what}s >= 0 as A:B:..." if n > 1 else
                                                                      f"one {what} >= 0"))
            changes[key] = parts if is_table else parts[0]
        return cls(**{**defaults, **changes})


def view_rng(seed, tick, viewpoint, stream=0):
    """The generator of what `viewpoint` detects at `tick` in the world of `seed` (any process)."""
    return default_rng([int(seed), int(tick), int(viewpoint), int(stream)])


def _fresh_draws(seed, tick, viewpoints, shape):
    """Uniform (V, *shape) and normal (V, *shape, 2) draws of this tick: a visible joint's
    confidence and its fresh noise, one generator per viewpoint."""
    rngs = [view_rng(seed, tick, v) for v in viewpoints]
    return np.stack([r.random(shape) for r in rngs]), np.stack([r.standard_normal((*shape, 2)) for r in rngs])


# the held draws of a joint: 0-2 an outlier (whether, which way, how far), 3-6 a hidden joint (missed,
# confidence, offset), 7 of the neck: a swap, of the body centre: a miss
HELD_DRAWS = 8
_MIX = np.uint64(0x9E3779B97F4A7C15)


def _splitmix(x):
    """SplitMix64's finaliser on uint64 arrays. Written out because numpy's generators draw one
    stream per seed, and a held mistake needs one draw per (viewpoint, person, joint, cell) at once."""
    x = x + _MIX
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _mix(h, keys):
    """The hash `h` with each of the broadcast integer `keys` mixed in, in turn."""
    with np.errstate(over="ignore"):
        for k in keys:
            h = _splitmix(h ^ np.asarray(k).astype(np.int64).astype(np.uint64))
    return h


def _uniform(h, n):
    """n uniform draws in [0, 1) per element of the hash `h`."""
    with np.errstate(over="ignore"):
        out = _splitmix(h[..., None] + np.arange(n, dtype=np.uint64))
    return (out >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


def hashed_uniform(keys, n):
    """n uniform draws in [0, 1) per element of the broadcast integer `keys`: the same keys, the same
    draws, in any process."""
    return _uniform(_mix(np.uint64(0), keys), n)


@lru_cache(maxsize=64)
def _joint_hash(seed, stream, viewpoints, P, J):
    """(V, P, J) hash of (seed, stream, viewpoint, person, joint) and each joint's grid offset
    (V, P, J, 2): what every tick's held draws start from, the same until the cameras move (made
    once, not every tick: it was five of a detection's seven rounds of mixing)."""
    vp = np.asarray(viewpoints).reshape(-1, 1, 1)
    person, joint = np.arange(P).reshape(1, P, 1), np.arange(J).reshape(1, 1, J)
    h = np.broadcast_to(_mix(np.uint64(0), [seed, stream, vp, person, joint]), (len(viewpoints), P, J)).copy()
    offset = _uniform(h, 2)
    h.flags.writeable = offset.flags.writeable = False
    return h, offset


def _held_draws(seed, tick, viewpoints, uv_1080, hold_px, n, stream=0):
    """n uniform draws (V, P, J, n) keyed by each joint's cell of hold_px in the image, so that they
    last while the view and the pose do (hold_px 0: keyed by the tick instead, fresh each tick)."""
    V, P, J = uv_1080.shape[:3]
    h, offset = _joint_hash(int(seed), int(stream), tuple(int(v) for v in np.ravel(viewpoints)), P, J)
    if hold_px <= 0:
        return _uniform(_mix(h, [tick, -1]), n)
    cell = np.floor(np.nan_to_num(uv_1080) / hold_px + offset).astype(np.int64)
    return _uniform(_mix(h, [cell[..., 0], cell[..., 1]]), n)


def _gauss(u1, u2):
    """Two normal draws from two uniform ones (Box-Muller)."""
    r = np.sqrt(-2.0 * np.log1p(-u1))
    return np.stack([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)], -1)


def _table(x, knots, values):
    return np.interp(x, knots, values)


def view_geometry(joints_cm, valid, camera_positions_cm, up=np.array([0.0, -1.0, 0.0])):
    """(elevation_deg, facing_cos), each (V, P): the angle of each camera above each person's centre,
    and the cosine between the person's facing (from the shoulders and hips) and the way to the
    camera, both in the floor's plane (1 faces it, -1 turns the back)."""
    V, P = len(camera_positions_cm), len(valid)
    if P == 0:
        return np.zeros((V, 0)), np.zeros((V, 0))
    pts = np.where(valid[..., None], joints_cm, np.nan)
    with np.errstate(invalid="ignore"):
        centre = np.nanmean(pts, 1)                                             # (P, 3)
    centre = np.nan_to_num(centre)
    ray = camera_positions_cm[:, None, :] - centre[None]                        # (V, P, 3)
    rise = ray @ up
    flat = ray - rise[..., None] * up
    elevation = np.degrees(np.arctan2(rise, np.linalg.norm(flat, axis=-1)))
    side = (pts[:, INDEX["l_shoulder"]] - pts[:, INDEX["r_shoulder"]]
            + pts[:, INDEX["l_hip"]] - pts[:, INDEX["r_hip"]])
    forward = np.cross(np.nan_to_num(side), up)                                # left x up: the way a body faces
    forward /= np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-9)
    facing = np.einsum("vpk,pk->vp", flat, forward) / np.maximum(np.linalg.norm(flat, axis=-1), 1e-9)
    return elevation, facing


def project(points_cm, K, dist, R, t):
    """Pixel positions (..., V, N, 2) and depths (..., V, N) of points (N, 3) in V cameras.

    OpenCV's model (k1, k2, p1, p2, k3), as Panoptic's `distCoef`; written out so that all cameras
    project in one batched call (cv2.projectPoints takes one camera at a time).
    """
    # (V, 3, N), rows contiguous: a quarter of einsum's time over (V, N, 3)
    cam = np.matmul(R, np.asarray(points_cm).T) + t[:, :, None]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = cam[:, 0] / z
        yn = cam[:, 1] / z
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


def what_a_view_shows(uv_1080, seen, in_view, valid):
    """(height_px, hidden_fraction), each (..., P): each person's height in the image (its joints in
    the image, px at 1080 lines; 0 with none) and the share of its joints hidden or outside."""
    shown = in_view & valid
    height = np.where(shown.any(-1), np.where(shown, uv_1080[..., 1], -np.inf).max(-1)
                      - np.where(shown, uv_1080[..., 1], np.inf).min(-1), 0.0)
    return height, 1 - (seen & valid).sum(-1) / np.maximum(valid.sum(-1), 1)


def detect(uv, seen, in_view, valid, resolution, seed, tick, viewpoints, config=None, geometry=None):
    """Simulated 2D detections (V, P, J, 3) = (x_px, y_px, confidence); x, y NaN and confidence 0
    where nothing is reported.

    uv (V, P, J, 2) true projections; seen (V, P, J) in the image and not occluded; in_view (V, P, J)
    in the image; valid (P, J) joints that exist; geometry (elevation_deg, facing_cos), each (V, P),
    from view_geometry (None: level and side-on); the noise is that of `viewpoints` (V,) at `tick` in
    the world of `seed`; config None is the default (fitted) detector.
    """
    config = config or default_detector()
    V, P, J, _ = uv.shape
    scale = (resolution[:, 1] / 1080.0)[:, None, None]
    out = np.full((V, P, J, 3), np.nan)
    out[..., 2] = 0.0
    if P == 0:
        return out
    elevation, facing = geometry if geometry is not None else (np.zeros((V, P)), np.zeros((V, P)))
    uv_1080 = uv / scale[..., None]
    visible = seen & valid
    hidden = in_view & ~seen & valid
    height, hidden_fraction = what_a_view_shows(uv_1080, seen, in_view, valid)

    def effect(by_elevation, by_height, by_facing, by_hidden=None):
        f = (_table(elevation, ELEVATION_KNOTS_DEG, by_elevation) * _table(height, HEIGHT_KNOTS_PX, by_height)
             * _table(facing, FACING_KNOTS, by_facing))
        if by_hidden is not None:
            f = f * _table(hidden_fraction, HIDDEN_KNOTS, by_hidden)
        return f[..., None]                                                           # (V, P, 1)

    sigma = config.visible_sigma_px * effect(config.sigma_by_elevation, config.sigma_by_height, config.sigma_by_facing)
    p_outlier = np.clip(config.outlier_prob * effect(config.outlier_by_elevation, config.outlier_by_height,
                                                     config.outlier_by_facing, config.outlier_by_hidden), 0, 1)
    fresh, fresh_gauss = _fresh_draws(seed, tick, viewpoints, (P, J))
    # a joint outside the image has no place in it (the world's frames carry 0 there): one cell for all
    shown_at = np.where(in_view[..., None], uv_1080, -1e9)
    held = _held_draws(seed, tick, viewpoints, shown_at, config.error_hold_px, HELD_DRAWS)
    held_noise = _held_draws(seed, tick, viewpoints, shown_at, config.noise_hold_px, 2, stream=1)

    c_lo, c_hi = config.visible_confidence
    conf = np.where(visible, c_lo + (c_hi - c_lo) * fresh, 0.0)
    noise = (np.sqrt(1 - config.noise_hold) * fresh_gauss
             + np.sqrt(config.noise_hold) * _gauss(held_noise[..., 0], held_noise[..., 1]))
    offset = noise * (sigma * JOINT_NOISE_SCALE)[..., None] * scale[..., None]
    # Confident mistakes on visible joints: land somewhere wrong, confidence unchanged.
    wrong = visible & (held[..., 0] < p_outlier)
    o_lo, o_hi = config.outlier_px
    angle = 2 * np.pi * held[..., 1]
    far = (o_lo + (o_hi - o_lo) * held[..., 2])[..., None] * scale[..., None]
    offset = np.where(wrong[..., None], far * np.stack([np.cos(angle), np.sin(angle)], -1), offset)
    # Hidden joints: missed, or reported far off with low confidence.
    guessed = hidden & (held[..., 3] >= config.hidden_miss_prob)
    h_lo, h_hi = config.hidden_confidence
    conf = np.where(guessed, h_lo + (h_hi - h_lo) * held[..., 4], conf)
    offset = np.where(guessed[..., None], _gauss(held[..., 5], held[..., 6]) * config.hidden_sigma_px
                      * scale[..., None], offset)
    reported = visible | guessed

    xy = uv + offset
    # Left/right swaps of whole people, as a backbone confused by a back view does (the neck's draw).
    p_swap = config.swap_prob * _table(facing, FACING_KNOTS, config.swap_by_facing)
    swap = held[:, :, INDEX["neck"], 7] < p_swap
    xy = np.where(swap[:, :, None, None], xy[:, :, FLIP], xy)
    conf = np.where(swap[:, :, None], conf[:, :, FLIP], conf)
    reported = np.where(swap[:, :, None], reported[:, :, FLIP], reported)

    # Whole-person misses: mostly hidden, too little of the body in the image, or small (the body
    # centre's draw).
    p_miss = (config.person_miss_prob * _table(elevation, ELEVATION_KNOTS_DEG, config.miss_by_elevation)
              * _table(height, HEIGHT_KNOTS_PX, config.miss_by_height)
              * _table(hidden_fraction, HIDDEN_KNOTS, config.miss_by_hidden))
    person_seen = ((hidden_fraction < config.person_miss_hidden_fraction)
                   & ((in_view & valid).sum(-1) >= config.min_visible_joints)
                   & (held[:, :, INDEX["body_center"], 7] >= p_miss))
    reported &= person_seen[..., None]

    out[..., :2] = np.where(reported[..., None], xy, np.nan)
    out[..., 2] = np.where(reported, conf, 0.0)
    return out


@lru_cache(maxsize=1)
def default_detector():
    """The fitted detector when models/detector-fitted.json is there, else DetectorConfig()'s."""
    return DetectorConfig.fitted() if FITTED.exists() else DetectorConfig()
