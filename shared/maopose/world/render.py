"""Camera images of the scene: each camera's view through its real calibration (K, R, t and
distortion), at a chosen resolution, of solid shaded bodies over the floor and the dome behind them.

The bodies are the capsules `sight` tests rays against, so what the image shows hidden is what the
world says is hidden. Drawn with OpenCV in depth order (the painter's algorithm: far capsules first)
rather than with a GL renderer: a capsule seen through a pinhole is, to within its end caps'
foreshortening, a thick line with round caps, which cv2.line draws anti-aliased; 7 people of 15
capsules at 456x256 take a few milliseconds on one core with no GPU, no display and nothing to
install (Mesa's offscreen GL would need a context per process and a read-back per view).

Appearance (skin, clothes, hair) is drawn from (seed, person), lighting from (seed, viewpoint): a
person keeps their clothes in every camera and every tick, a camera its light. `labels=True` also
returns which capsule each pixel shows, for checking the image against `sight`.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ..skeleton import CAPSULE_JOINTS, CAPSULE_RADIUS_CM, INDEX
from .detector import project
from .sight import point_segment_distance, segment_distance

DEFAULT_SIZE_PX = (456, 256)   # the input size Lightweight OpenPose runs at
FLOOR_RADIUS_CM = 420.0        # the Panoptic dome's floor, centred under the people
PIECES = 2             # strokes per capsule along its axis, each sorted by its own depth
MIN_DEPTH_CM = 10.0            # capsules with an end nearer than this to the camera are not drawn

# what each capsule is dressed in: 0 shirt, 1 trousers, 2 skin, 3 hair
_PART = {("neck", "body_center"): 0, ("l_shoulder", "r_shoulder"): 0, ("l_hip", "r_hip"): 1,
         ("l_shoulder", "l_hip"): 0, ("r_shoulder", "r_hip"): 0, ("l_shoulder", "l_elbow"): 0,
         ("r_shoulder", "r_elbow"): 0, ("l_elbow", "l_wrist"): 2, ("r_elbow", "r_wrist"): 2,
         ("l_hip", "l_knee"): 1, ("r_hip", "r_knee"): 1, ("l_knee", "l_ankle"): 1, ("r_knee", "r_ankle"): 1,
         ("l_ear", "r_ear"): 3, ("neck", "nose"): 2}
_NAMES = {v: k for k, v in INDEX.items()}
CAPSULE_PART = np.array([_PART[(_NAMES[a], _NAMES[b])] for a, b in CAPSULE_JOINTS])
K_CAPSULES = len(CAPSULE_JOINTS)

_SKIN = np.array([[224, 196, 172], [198, 160, 130], [160, 118, 88], [110, 78, 56], [236, 208, 190]], float)
_HAIR = np.array([[30, 25, 20], [70, 50, 30], [120, 90, 50], [160, 160, 160], [20, 20, 20]], float)


@dataclass
class Camera:
    """One camera's calibration at the rendered size: K scaled from the calibration's resolution."""
    K: np.ndarray       # (3, 3) at size_px
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray
    size_px: tuple      # (w, h)

    @classmethod
    def of(cls, dome, viewpoint, size_px=DEFAULT_SIZE_PX):
        w, h = dome.resolution[viewpoint]
        scale = np.diag([size_px[0] / w, size_px[1] / h, 1.0])
        return cls(scale @ dome.K[viewpoint], dome.R[viewpoint], dome.t[viewpoint], dome.dist[viewpoint],
                   tuple(int(s) for s in size_px))


def appearance(seed, people):
    """(P, 4, 3) RGB colours of each person's shirt, trousers, skin and hair, drawn from the seed."""
    rng = np.random.default_rng([seed, 7919])
    hue = rng.uniform(0, 180, (people, 2))
    sat = rng.uniform(60, 230, (people, 2))
    val = rng.uniform(60, 240, (people, 2))
    hsv = np.stack([hue, sat, val], -1).astype(np.uint8)                          # (P, 2, 3)
    clothes = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(people, 2, 3).astype(float)
    skin = _SKIN[rng.integers(len(_SKIN), size=people)]
    hair = _HAIR[rng.integers(len(_HAIR), size=people)]
    return np.concatenate([clothes, skin[:, None], hair[:, None]], 1)


def lighting(seed, viewpoint):
    """(gain per RGB channel, light direction in the image, background RGB top and bottom) of one camera."""
    rng = np.random.default_rng([seed, int(viewpoint), 104729])
    gain = rng.uniform(0.75, 1.2) * rng.uniform(0.9, 1.1, 3)
    angle = rng.uniform(0, 2 * np.pi)
    top = rng.uniform(40, 120, 3)
    bottom = top * rng.uniform(0.4, 0.9)
    return gain, np.array([np.cos(angle), np.sin(angle)]), top, bottom


def _floor_and_dome(camera, seed, viewpoint):
    """The image of the empty dome (h, w, 3) uint8: the floor, a disk on y = 0 with a checkerboard,
    where a pixel's ray meets it, and the dome's wall behind, lit as `lighting` says. Ray-cast per
    pixel without the lens distortion (a backdrop; the bodies are projected exactly)."""
    w, h = camera.size_px
    gain, _, top, bottom = lighting(seed, viewpoint)
    # cast at half the size and scaled up: a backdrop needs no more, and a new camera's costs 4x less
    u, v = np.meshgrid(np.arange(0, w, 2) + 1.0, np.arange(0, h, 2) + 1.0)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T @ camera.R   # (h, w, 3) world
    centre = -camera.R.T @ camera.t
    with np.errstate(divide="ignore", invalid="ignore"):
        along = -centre[1] / rays[..., 1]                      # to y = 0
    hit = centre + along[..., None] * rays
    floor = (along > 0) & (np.hypot(hit[..., 0], hit[..., 2]) < FLOOR_RADIUS_CM)
    ramp = (v / h)[..., None]
    image = top * (1 - ramp) + bottom * ramp
    checker = ((np.floor(hit[..., 0] / 50) + np.floor(hit[..., 2] / 50)) % 2)[..., None]
    floor_rgb = np.array([150.0, 140.0, 125.0]) * (0.85 + 0.15 * checker)
    image = np.clip(np.where(floor[..., None], floor_rgb, image) * gain, 0, 255).astype(np.uint8)
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)


# a box's faces as corner indices of Boxes.corners_cm (bottom, top, its sides), and each face's shade
_BOX_FACES = np.array([[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]])
_BOX_SHADE = np.array([0.5, 1.0, 0.7, 0.8, 0.6, 0.9])
_CHAIR_RGB = np.array([120.0, 82.0, 50.0])


def _draw_boxes(image, boxes, camera, gain):
    """Boxes (world.chairs.Boxes) painted on `image` face by face, far faces first; a box with a
    corner behind the camera is left out."""
    corners = boxes.corners_cm()                                                  # (K, 8, 3)
    uv, z, _ = project(corners.reshape(-1, 3), camera.K[None], camera.dist[None], camera.R[None], camera.t[None])
    uv, z = uv[0].reshape(-1, 8, 2), z[0].reshape(-1, 8)
    faces = [(z[k, f].mean(), k, i) for k in range(len(boxes)) if (z[k] > MIN_DEPTH_CM).all()
             for i, f in enumerate(_BOX_FACES)]
    for _, k, i in sorted(faces, reverse=True):
        colour = np.clip(_CHAIR_RGB * _BOX_SHADE[i] * gain, 0, 255).tolist()
        cv2.fillConvexPoly(image, np.rint(uv[k, _BOX_FACES[i]] * 16).astype(np.int32), colour, cv2.LINE_AA, 4)
    return image


class Renderer:
    """Draws views of the scene; keeps each camera's empty dome, with the scene's chairs in it (they
    do not change with the tick)."""

    def __init__(self, seed=0, size_px=DEFAULT_SIZE_PX, chairs=None):
        self.seed, self.size_px, self.chairs = seed, tuple(size_px), chairs
        self._backdrops = {}

    def backdrop(self, camera, viewpoint):
        key = (int(viewpoint), camera.size_px)
        if key not in self._backdrops:
            image = _floor_and_dome(camera, self.seed, viewpoint)
            if self.chairs is not None and len(self.chairs):
                # behind every body: the world's sight does not count chairs as occluders
                image = _draw_boxes(image, self.chairs, camera, lighting(self.seed, viewpoint)[0])
            self._backdrops[key] = image
        return self._backdrops[key]

    def render(self, joints_cm, valid, camera, viewpoint=0, labels=False):
        """The RGB image (h, w, 3) uint8 of people (P, J, 3) cm seen by `camera`; with `labels`, also
        (h, w) uint16: 1 + p * K_CAPSULES + k where capsule k of person p is in front, 0 elsewhere."""
        image = self.backdrop(camera, viewpoint).copy()
        label = np.zeros(image.shape[:2], np.uint16) if labels else None
        for start, end, thick, dark, lit, lit_start, lit_end, lit_thick, tag in \
                _strokes(joints_cm, valid, camera, self.seed, viewpoint):
            cv2.line(image, start, end, dark, thick, cv2.LINE_AA, 4)
            cv2.line(image, lit_start, lit_end, lit, lit_thick, cv2.LINE_AA, 4)
            if labels:
                cv2.line(label, start, end, tag, thick, cv2.LINE_8, 4)
        return (image, label) if labels else image


def _pieces(joints_cm):
    """(P, K, PIECES, 2, 3) the ends of each capsule's pieces: a capsule is drawn as PIECES strokes
    along its axis, each in its own place in the depth order, so that a long capsule seen end-on
    (the shoulders from the side) is in front with its near end only."""
    a, b = joints_cm[:, CAPSULE_JOINTS[:, 0]], joints_cm[:, CAPSULE_JOINTS[:, 1]]   # (P, K, 3)
    f = np.linspace(0.0, 1.0, PIECES + 1)[:, None]
    cuts = a[:, :, None] + (b - a)[:, :, None] * f                                   # (P, K, PIECES + 1, 3)
    return np.stack([cuts[:, :, :-1], cuts[:, :, 1:]], 3)


def _strokes(joints_cm, valid, camera, seed, viewpoint):
    """The OpenCV strokes of every capsule piece in view, far first (nearer ones paint over them):
    (start, end, thickness, dark colour, lit colour, lit start, lit end, lit thickness, label), in
    1/16 px (4 fractional bits). Computed for all pieces at once; the caller only draws."""
    P = len(joints_cm)
    if P == 0:
        return []
    w, h = camera.size_px
    gain, light, _, _ = lighting(seed, viewpoint)
    ends = _pieces(np.nan_to_num(joints_cm))
    uv, z, rn = project(ends.reshape(-1, 3), camera.K[None], camera.dist[None], camera.R[None], camera.t[None])
    uv, z, rn = uv[0].reshape(ends.shape[:-1] + (2,)), z[0].reshape(ends.shape[:-1]), rn[0].reshape(ends.shape[:-1])
    # where the distortion model folds back (far outside the image), a projection means nothing
    corner = np.hypot(max(camera.K[0, 2], w - camera.K[0, 2]) / camera.K[0, 0],
                      max(camera.K[1, 2], h - camera.K[1, 2]) / camera.K[1, 1])
    usable = ((z > MIN_DEPTH_CM) & (rn < 1.15 * corner) & np.isfinite(uv).all(-1)).all(-1)  # (P, K, PIECES)
    usable &= (valid[:, CAPSULE_JOINTS[:, 0]] & valid[:, CAPSULE_JOINTS[:, 1]])[..., None]
    p_idx, k_idx, i_idx = np.nonzero(usable)
    depth = z[p_idx, k_idx, i_idx].mean(-1)
    radius = np.minimum(camera.K[0, 0] * CAPSULE_RADIUS_CM[k_idx] / depth, w)          # px
    order = np.argsort(-depth, kind="stable")
    p_idx, k_idx, i_idx, radius = p_idx[order], k_idx[order], i_idx[order], radius[order]
    start = np.round(uv[p_idx, k_idx, i_idx, 0] * 16).astype(int)
    end = np.round(uv[p_idx, k_idx, i_idx, 1] * 16).astype(int)
    shift = np.round(light[None] * 0.35 * radius[:, None] * 16).astype(int)
    base = np.clip(appearance(seed, P)[p_idx, CAPSULE_PART[k_idx]] * gain, 0, 255)
    thick = np.maximum(1, np.round(2 * radius)).astype(int)
    lit_thick = np.maximum(1, np.round(1.1 * radius)).astype(int)
    tags = 1 + (p_idx * K_CAPSULES + k_idx) * PIECES + i_idx
    columns = (start, end, thick, 0.55 * base, base, start + shift, end + shift, lit_thick, tags)
    return [tuple(tuple(x) if isinstance(x, list) else x for x in row)
            for row in zip(*(c.tolist() for c in columns))]


def visible_in_image(label, uv_px, joints_cm, valid, in_view, camera_cm):
    """(P, J) True where joint (p, j) is seen in the image: at its pixel the image shows a piece
    of the person's own body that contains the joint (as `sight` counts, that flesh does not hide
    it), or a piece that lies behind the joint (the skull behind the eyes, seen from the front); a
    piece between the camera and the joint hides it. uv_px (P, J, 2) at the label image's size;
    camera_cm (3,) the camera's centre."""
    P, J = valid.shape
    h, w = label.shape
    u = np.clip(np.floor(np.nan_to_num(uv_px[..., 0])).astype(int), 0, w - 1)
    v = np.clip(np.floor(np.nan_to_num(uv_px[..., 1])).astype(int), 0, h - 1)
    shown = label[v, u].astype(int) - 1                                           # (P, J); -1 the backdrop
    piece = np.maximum(shown, 0)
    person, capsule = piece // (K_CAPSULES * PIECES), piece // PIECES % K_CAPSULES
    safe = np.nan_to_num(joints_cm)
    ends = np.moveaxis(safe[person[..., None], CAPSULE_JOINTS[capsule]], -1, 0)     # (3, P, J, 2) whole capsule
    joints = np.moveaxis(safe, -1, 0)                                              # (3, P, J)
    radius = CAPSULE_RADIUS_CM[capsule]
    contains = point_segment_distance(joints, ends[..., 0], ends[..., 1]) <= radius * 1.02
    own = person == np.arange(P)[:, None]
    in_front = segment_distance(camera_cm[:, None, None], joints, ends[..., 0], ends[..., 1]) < radius
    return in_view & valid & ((shown < 0) | (own & contains) | ~in_front)


def encode_jpeg(image_rgb, quality=90):
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()


def decode_jpeg(data):
    """RGB (h, w, 3) uint8 of JPEG bytes, or None where they do not decode."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
