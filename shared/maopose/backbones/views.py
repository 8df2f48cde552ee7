"""Rendered views with their truth, for training a 2D backbone and for scoring one: each view is an
image, the people's true keypoints in it, which of them are in the image and which are hidden
(by `sight`, as the world judges), the camera's elevation above its target and each person's height
in pixels."""

from dataclasses import dataclass

import numpy as np

from ..world.detector import project
from ..world.photographs import ViewMix, photograph
from ..world.render import Camera, Renderer
from ..world.scenes import make_people
from ..world.sight import occluded


@dataclass
class View:
    image: np.ndarray        # (h, w, 3) uint8 RGB
    uv_px: np.ndarray        # (P, J, 2) true projections at the image's size
    in_image: np.ndarray     # (P, J)
    seen: np.ndarray         # (P, J) in the image and not hidden
    elevation_deg: float     # of the camera above the people it looks at
    height_px: np.ndarray    # (P,) each person's height in the image (head to ankles)


def view_of(renderer, camera, centre_cm, joints_cm, valid, viewpoint, elevation_deg):
    image = renderer.render(joints_cm, valid, camera, viewpoint)
    P, J = valid.shape
    uv, z, _ = project(np.nan_to_num(joints_cm).reshape(-1, 3), camera.K[None], camera.dist[None], camera.R[None],
                       camera.t[None])
    uv, z = uv[0].reshape(P, J, 2), z[0].reshape(P, J)
    w, h = camera.size_px
    inside = valid & (z > 1.0) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    seen = inside & ~occluded(joints_cm, valid, centre_cm[None])[0]
    ys = np.where(valid, uv[..., 1], np.nan)
    height = np.nan_to_num(np.nanmax(ys, 1) - np.nanmin(ys, 1)) if valid.any() else np.zeros(P)
    return View(image, uv, inside, seen, elevation_deg, height)


class PhotographedScenes:
    """Random photographs of seeded procedural scenes (the seeds given, never others)."""

    def __init__(self, dome, scenes, seeds, frames=60, fps=10.0, mix=ViewMix(), size_px=(456, 256)):
        self.dome, self.mix, self.size_px = dome, mix, tuple(size_px)
        self.people = [(seed, make_people(scene, frames, fps, None, seed)) for scene in scenes for seed in seeds]

    def sample(self, rng):
        seed, people = self.people[rng.integers(len(self.people))]
        frame = int(rng.integers(people.frames))
        joints, valid = people.joints_cm[frame], people.valid[frame]
        camera, elevation, centre = photograph(self.dome, joints, valid, rng, self.mix, self.size_px)
        # a photographer's camera has no fixed place: its backdrop is drawn for it alone
        renderer = Renderer(seed, self.size_px, people.chairs)
        return view_of(renderer, camera, centre, joints, valid, int(rng.integers(1 << 30)), elevation)


def dome_views(dome, scene, seed, ticks, size_px=(456, 256)):
    """The views of every viewpoint of `dome` at `ticks` of a scene and seed: what the rig's cameras
    see (the held-out views a backbone is scored on)."""
    people = make_people(scene, max(ticks) + 1, 10.0, None, seed)
    renderer = Renderer(seed, size_px, people.chairs)
    centre = people.joints_cm[..., :].reshape(-1, 3)
    target = np.nanmean(np.where(people.valid.reshape(-1)[:, None], centre, np.nan), 0)
    for tick in ticks:
        joints, valid = people.joints_cm[tick], people.valid[tick]
        for vp in range(dome.size):
            camera = Camera.of(dome, vp, size_px)
            rise = target[1] - dome.positions[vp][1]       # y points down: a camera above has a smaller y
            flat = np.hypot(*(dome.positions[vp] - target)[[0, 2]])
            yield vp, tick, view_of(renderer, camera, dome.positions[vp], joints, valid, vp,
                                    float(np.degrees(np.arctan2(rise, flat))))
