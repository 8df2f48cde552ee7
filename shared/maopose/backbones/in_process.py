"""A pixel backbone inside `maopose eval`: the viewpoints a planner looks at are imaged (rendered, or
read from a Panoptic video folder), run through the backend as the backbone service runs it (JPEG
frames, one batch), and its people, who come without identities, are given the identity of the
true person they match in the image (the Hungarian assignment on 2D distance, as a bottom-up
estimator is scored), so that the evaluation's fusion by identity runs on them. The stack instead
associates them across views by epipolar geometry (fusion/association.py)."""

import numpy as np

from ..metrics import assign, mean_joint_distance
from ..world.render import Camera, Renderer, encode_jpeg

MATCH_PX = 120.0   # at 1080 lines: a detection further than this from every true person is nobody


class PixelDetections:
    def __init__(self, backend, seed, images=None, size_px=(456, 256)):
        """`images(tick, viewpoint)` -> RGB image (a video folder's frames); default: the renderer."""
        self.backend, self.images, self.seed, self.size_px = backend, images, seed, tuple(size_px)
        self.renderer = None     # made for the first world it images (its chairs are in the backdrops)

    def __call__(self, world, tick, vps, uv_px):
        """(V, P, J, 3) detections of viewpoints `vps` at `tick`, by identity; uv_px (V, P, J, 2) are
        the true projections the identities are matched on."""
        joints, valid = world.truth(tick)
        P, J = valid.shape
        if self.renderer is None:
            self.renderer = Renderer(self.seed, self.size_px, world.people.chairs)
        frames = []
        for i, vp in enumerate(vps):
            image = self.images(tick, vp) if self.images else \
                self.renderer.render(joints, valid, Camera.of(world.dome, vp, self.renderer.size_px), vp)
            frames.append({"image": encode_jpeg(image), "image_encoding": "jpeg", "camera": i,
                           "resolution_px": [int(x) for x in world.dome.resolution[vp]]})
        out = np.full((len(vps), P, J, 3), np.nan)
        out[..., 2] = 0.0
        for v, inferred in enumerate(self.backend.infer_batch(frames)):
            people = inferred.people
            if len(people) == 0 or P == 0:
                continue
            scale = world.dome.resolution[vps[v]][1] / 1080.0
            rows, cols = assign(mean_joint_distance(people[..., :2], uv_px[v], valid), MATCH_PX * scale)
            out[v, cols] = people[rows]
        return out
