"""Quasi feature maps [C, H, W] at stride 8, rendered from the detector's output.

What a 2D backbone's feature map would carry, rendered directly (as the MAO-Pose paper did for its
drone experiment): one heat map per joint from the detections (height = confidence), a depth-coded
skeleton (nearer bones brighter), and an occlusion cue (joints reported with low confidence).
Every joint and bone sample is splatted as a 3x3 patch and all maps are summed by one bincount,
never a loop over pixels.
"""

from dataclasses import dataclass

import numpy as np

from ..skeleton import BONES, J

INPUT_WIDTH_PX = 192      # the backbone's input: the image resized to this width
STRIDE = 8
SIGMA_CELLS = 1.0
LOW_CONFIDENCE = 0.5      # detections below this feed the occlusion cue
BONE_SAMPLES = 3
NEAR_CM, FAR_CM = 150.0, 450.0
WIRE_DTYPE = np.float16   # features travel on the bus, and sit in the training cache, as float16


@dataclass(frozen=True)
class FeatureShape:
    channels: int
    height: int
    width: int

    def as_tuple(self):
        return (self.channels, self.height, self.width)


def feature_shape(resolution=(1920, 1080)):
    w, h = resolution
    height_px = round(INPUT_WIDTH_PX * h / w)
    return FeatureShape(J + 2, -(-height_px // STRIDE), INPUT_WIDTH_PX // STRIDE)


def _splat(maps, cx, cy, weight, shape):
    """Gaussians (sigma 1 cell, cut at the 3x3 cells around each centre) as (flat index, weight)
    pairs for one bincount over all points of all views and channels: no loop over pixels or joints.

    maps: (M,) index of the (view, channel) map of each point; cx, cy, weight: (M,) float32.
    """
    H, W = shape
    ok = np.isfinite(cx) & np.isfinite(cy) & (weight > 0)
    maps, cx, cy, weight = maps[ok], cx[ok], cy[ok], weight[ok]
    ix, iy = np.rint(cx).astype(np.int32), np.rint(cy).astype(np.int32)
    off = np.array([-1, 0, 1], np.int32)
    gx_i, gy_i = ix[:, None] + off, iy[:, None] + off                              # (M, 3)
    gx = np.exp(np.float32(-0.5 / SIGMA_CELLS ** 2) * (gx_i - cx[:, None]) ** 2) * ((gx_i >= 0) & (gx_i < W))
    gy = np.exp(np.float32(-0.5 / SIGMA_CELLS ** 2) * (gy_i - cy[:, None]) ** 2) * ((gy_i >= 0) & (gy_i < H))
    w = (weight[:, None] * gy)[:, :, None] * gx[:, None, :]                             # (M, 3, 3)
    rows = (maps[:, None] * H + np.clip(gy_i, 0, H - 1)) * W                              # (M, 3)
    flat = rows[:, :, None] + np.clip(gx_i, 0, W - 1)[:, None, :]
    return flat.ravel(), w.ravel()


def render(detections, depth_cm, resolution=(1920, 1080)):
    """Feature maps (V, C, H, W) float32 for detections (V, P, J, 3) and true depths (V, P, J)."""
    shape = feature_shape(resolution)
    C, H, W = shape.as_tuple()
    V, P = detections.shape[:2]
    if P == 0:
        return np.zeros((V, C, H, W), np.float32)
    cell = resolution[0] / INPUT_WIDTH_PX * STRIDE  # image px per feature cell
    xy = (detections[..., :2] / cell - 0.5).astype(np.float32).reshape(V, -1, 2)
    conf = np.where(np.isfinite(detections[..., 2]), detections[..., 2], 0.0).astype(np.float32)
    view = np.arange(V, dtype=np.int32)[:, None]

    # Joint heat maps (height = confidence), and the occlusion cue: the low-confidence joints
    # again, one channel further on.
    joint_map = view * C + np.tile(np.arange(J, dtype=np.int32), P)                    # (V, P * J)
    low = conf.reshape(V, -1) < LOW_CONFIDENCE

    # Skeleton: points along each bone, weighted by nearness (1 near .. 0 far).
    s = ((np.arange(BONE_SAMPLES) + 0.5) / BONE_SAMPLES).astype(np.float32)
    a, b = BONES[:, 0], BONES[:, 1]
    both = (conf[..., a] > 0) & (conf[..., b] > 0)
    joints_xy = xy.reshape(V, P, J, 2)
    pts = (joints_xy[..., a, None, :] * (1 - s[:, None])
           + joints_xy[..., b, None, :] * s[:, None]).reshape(V, -1, 2)                  # (V, P * B * S, 2)
    depth = depth_cm[..., a, None] * (1 - s) + depth_cm[..., b, None] * s
    near = (np.clip((FAR_CM - depth) / (FAR_CM - NEAR_CM), 0, 1) * both[..., None] / BONE_SAMPLES).astype(np.float32)

    # every point of every view in one splat and one bincount: joints, then occlusion cues, then bones
    maps = np.concatenate([joint_map.ravel(), np.broadcast_to(view * C + J + 1, low.shape)[low],
                           np.repeat(view.ravel() * C + J, near[0].size)])
    x, y = (np.concatenate([xy[..., k].ravel(), xy[..., k][low], pts[..., k].ravel()]) for k in (0, 1))
    weight = np.concatenate([conf.ravel(), conf.reshape(V, -1)[low], near.ravel()])
    index, w = _splat(maps, x, y, weight, (H, W))
    return np.minimum(np.bincount(index, w, minlength=V * C * H * W), 1.0).astype(np.float32).reshape(V, C, H, W)


def people_detected(detections):
    """(..., P, J, 3) -> (...,) people with at least one detected joint (N1 of the agent's state)."""
    return np.isfinite(detections[..., 0]).any(-1).sum(-1).astype(np.float32)
