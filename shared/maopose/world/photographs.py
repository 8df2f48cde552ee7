"""Views of the scene as ordinary photographs are taken: cameras placed around the people at a
height drawn as public 2D pose datasets have them (most near eye level, few from high above), aimed
at a person or the group, with the intrinsics of a real Panoptic camera. A 2D backbone trained on
them is as unsure of steep top-down views as real backbones are."""

from dataclasses import dataclass

import numpy as np

from .render import Camera

EYE_LEVEL_DEG = (8.0, 10.0)    # mean and spread of the elevation of most photographs (above the target)
HIGH_VIEW_SHARE = 0.1          # the share of views from high above ...
HIGH_VIEW_DEG = (35.0, 75.0)   # ... at an elevation drawn uniformly from this range
DISTANCE_CM = (220.0, 520.0)
FOCAL_JITTER = (0.8, 1.25)
DOWN = np.array([0.0, 1.0, 0.0])   # Panoptic's y points down


@dataclass(frozen=True)
class ViewMix:
    """How the elevations of training views are drawn (stated in the backbone's model card)."""
    eye_level_deg: tuple = EYE_LEVEL_DEG
    high_view_share: float = HIGH_VIEW_SHARE
    high_view_deg: tuple = HIGH_VIEW_DEG

    def elevation_deg(self, rng):
        if rng.random() < self.high_view_share:
            return float(rng.uniform(*self.high_view_deg))
        return float(np.clip(rng.normal(*self.eye_level_deg), -10.0, self.high_view_deg[0]))


def look_at(centre_cm, target_cm):
    """(R, t) of a camera at `centre` looking at `target`, image y pointing down the world's y."""
    z = target_cm - centre_cm
    z = z / np.linalg.norm(z)
    x = np.cross(DOWN, z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ centre_cm


def photograph(dome, joints_cm, valid, rng, mix=ViewMix(), size_px=(456, 256)):
    """A random photographer's Camera for people (P, J, 3), and its elevation in degrees."""
    alive = valid.any(1)
    people = joints_cm[alive]
    body = np.nanmean(np.where(valid[alive][..., None], people, np.nan), axis=1)        # (P', 3)
    target = body[rng.integers(len(body))] if rng.random() < 0.6 else np.nanmean(body, 0)
    target = target + rng.normal(0, 15.0, 3)
    elevation = np.radians(mix.elevation_deg(rng))
    azimuth = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(*DISTANCE_CM)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), -np.sin(elevation), np.cos(elevation) * np.sin(azimuth)])
    centre = target + distance * direction
    centre[1] = min(centre[1], -20.0)   # never under the floor
    R, t = look_at(centre, target)
    real = Camera.of(dome, int(rng.integers(dome.size)), size_px)
    K = real.K.copy()
    K[:2, :2] *= rng.uniform(*FOCAL_JITTER)
    K[:2, 2] = np.array(size_px) / 2.0 + rng.normal(0, 4.0, 2)
    return Camera(K, R, t, np.zeros(5), tuple(size_px)), float(np.degrees(elevation)), centre
