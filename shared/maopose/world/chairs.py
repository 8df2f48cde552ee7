"""Chairs: the boxes that seated people sit on (the mafia scene's circle), which are also the scene
objects e of the human-dynamics refinement (their height, size and location).

A chair is a solid box standing on the floor, its top the seat (no backrest: the seated bodies here
lean on nothing), as high as its sitter's knees less their thighs' thickness (their thighs level,
or the knees a little higher). Boxes are in the world's frame (cm, y down, the floor y = 0); a
box's yaw is the direction its sitter faces, as a person's heading: forward (cos yaw, 0, sin yaw),
left = up × forward. Chairs are furniture the cameras see past: `sight` does not count them as
occluders, and the renderer paints them behind the people, so the images agree with `sight`.
"""

from dataclasses import dataclass

import numpy as np

SEAT_BELOW_KNEE_CM = (0.0, 3.0)  # a seat below the height that puts its sitter's thighs level, drawn per chair
SEAT_HALF_CM = 20.0            # half the seat's width and depth
HIP_ABOVE_SEAT_CM = 10.0       # a sitter's hip joints above the seat: the pelvis's capsule radius
SEAT_AHEAD_CM = 10.0           # the seat's centre ahead of the sitter's pelvis: the thighs lie on it


@dataclass
class Boxes:
    centre_cm: np.ndarray   # (K, 3)
    half_cm: np.ndarray     # (K, 3) half width (along left), half height, half depth (along forward)
    yaw: np.ndarray         # (K,)

    def __len__(self):
        return len(self.yaw)

    @property
    def height_cm(self):
        """(K,) the top above the floor."""
        return -(self.centre_cm[:, 1] - self.half_cm[:, 1])

    def forward(self):
        return np.stack([np.cos(self.yaw), np.zeros_like(self.yaw), np.sin(self.yaw)], -1)

    def left(self):
        # up × forward with up = (0, -1, 0), as a person's left (world/scenes.py)
        return np.stack([-np.sin(self.yaw), np.zeros_like(self.yaw), np.cos(self.yaw)], -1)

    def corners_cm(self):
        """(K, 8, 3): the box's corners, bottom four then top four."""
        signs = np.array([[a, b, c] for b in (1, -1) for a in (-1, 1) for c in (-1, 1)], float)  # y down: +1 bottom
        axes = np.stack([self.left(), np.broadcast_to([0.0, 1.0, 0.0], self.left().shape), self.forward()], 1)
        offsets = (signs[None] * self.half_cm[:, None]) @ axes                  # (K, 8, 3)
        return self.centre_cm[:, None] + offsets

    def moved(self, offset_cm):
        return Boxes(self.centre_cm + offset_cm, self.half_cm.copy(), self.yaw.copy())

    @classmethod
    def from_list(cls, items):
        """The inverse of to_list."""
        return cls(np.array([i["centre_cm"] for i in items], float).reshape(-1, 3),
                   np.array([i["half_cm"] for i in items], float).reshape(-1, 3),
                   np.array([i["yaw_rad"] for i in items], float))

    def to_list(self):
        """[{centre_cm, half_cm, yaw_rad}] for JSON."""
        return [{"centre_cm": c.round(2).tolist(), "half_cm": h.round(2).tolist(), "yaw_rad": round(float(y), 4)}
                for c, h, y in zip(self.centre_cm, self.half_cm, self.yaw)]


def chairs_under(pelvis_xz_cm, yaw, seat_height_cm):
    """A chair under each sitter: pelvis floor positions (K, 2), the yaw they face (K,), the seats'
    heights (K,)."""
    forward = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    centre_xz = pelvis_xz_cm + SEAT_AHEAD_CM * forward
    centre = np.stack([centre_xz[:, 0], -seat_height_cm / 2.0, centre_xz[:, 1]], -1)
    half = np.stack([np.full(len(yaw), SEAT_HALF_CM), seat_height_cm / 2.0, np.full(len(yaw), SEAT_HALF_CM)], -1)
    return Boxes(centre, half, np.asarray(yaw, float))


def draw_seat_drops(seed, n):
    """How far each chair's seat is below where its sitter's thighs would lie level, from a stream of
    its own (the scene's other draws stay as they were)."""
    return np.random.default_rng([seed, 0x0C4A1]).uniform(*SEAT_BELOW_KNEE_CM, n)
