"""The scene objects e of the refinement (a seat: its height, size and location), the scene reward
r_scene = w_dist r_dist + w_align r_align + w_com r_com, and scene fitting e* = argmax_e Σ_n f_n(e),
f_n(e) = V^{π_n}(s(t_{n-1}), e) − V^{π_n}(s(t_n), e), as the dynamics paper defines them.

A seat is estimated first from the person's own estimate (the pelvis low and still over a spot for
a while: a box under it), then fitted among seats around it by the windows' values. The windows'
policies were trained with the seat drawn around that first estimate; their learned critics came
out nearly linear in the seat's place and height (docs/BENCHMARKS.md, "Chairs"), so that their
argmax is always a corner of the search, and the values are estimated by playing the policies on
each candidate instead (fit_by_returns; fit_by_critic is the critics'). In the simulation frame (m,
z up), as character.py.
"""

from dataclasses import dataclass

import numpy as np

from ..skeleton import INDEX
from .character import SEAT_HALF_M, from_sim, to_sim

SEAT_BELOW_HIP_M = 0.10     # the hip joints above a seat: the buttocks' soft tissue (the pelvis capsule)
SITTING_DROP = 0.75         # sitting: the hips below this share of the standing hip height ...
SITTING_S = 1.0             # ... for this long at least, over one spot
# r_scene's weights and sharpness; its share of the reward on the frames the seat is in use
W_SCENE = {"dist": 0.5, "align": 0.25, "com": 0.25}
ALPHA_SCENE = {"dist": 50.0, "align": 5.0, "com": 50.0}
SCENE_SHARE = 0.3
# the seats the policies are trained on, and scene fitting chooses among within that range (outside
# it a policy only extrapolates): around the first estimate (m); an odd count on each axis, so that
# the middle candidate is the first estimate itself
TRAIN_JITTER_M = np.array([0.06, 0.06, 0.05])          # forward, left, height
FIT_GRID_M = tuple(np.linspace(-j, j, n) for j, n in zip(TRAIN_JITTER_M, (5, 3, 7)))
N_FEATURES = 7


@dataclass
class Seat:
    """A box standing on the floor; yaw the direction its sitter faces (its local x)."""
    centre_xy_m: np.ndarray   # (2,)
    height_m: float           # of its top
    yaw: float
    half_m: float = SEAT_HALF_M

    @property
    def forward(self):
        return np.array([np.cos(self.yaw), np.sin(self.yaw)])

    @property
    def left(self):
        return np.array([-np.sin(self.yaw), np.cos(self.yaw)])

    def moved(self, forward_m=0.0, left_m=0.0, height_m=0.0):
        return Seat(self.centre_xy_m + forward_m * self.forward + left_m * self.left, self.height_m + height_m,
                    self.yaw, self.half_m)

    def target_m(self):
        """The target zone of the pelvis: over the seat's back half, its hips above the top."""
        xy = self.centre_xy_m - 0.5 * self.half_m * self.forward
        return np.array([xy[0], xy[1], self.height_m + SEAT_BELOW_HIP_M])

    @classmethod
    def from_world(cls, boxes, k):
        """Chair k of world.chairs.Boxes in the simulation frame."""
        centre = to_sim(boxes.centre_cm[k])
        return cls(centre[:2], float(boxes.height_cm[k]) / 100.0, float(boxes.yaw[k]),
                   float(boxes.half_cm[k, 2]) / 100.0)

    def to_world(self):
        """{centre_cm, half_cm, yaw_rad} as world.chairs.Boxes.to_list writes a chair."""
        centre = from_sim(np.array([self.centre_xy_m[0], self.centre_xy_m[1], self.height_m / 2.0]))
        return {"centre_cm": centre.round(2).tolist(),
                "half_cm": [round(100 * self.half_m, 2), round(50 * self.height_m, 2), round(100 * self.half_m, 2)],
                "yaw_rad": round(float(self.yaw), 4)}


def estimate_seat(joints_m, hip_height_m, fps):
    """The seat under a person of (T, J, 3) joints (sim frame, gaps filled) standing `hip_height_m`
    tall at the hips, or None if they never sit: the frames where the pelvis is below SITTING_DROP of
    it, if they last SITTING_S; a box under the pelvis there, its top SEAT_BELOW_HIP_M below the hips,
    facing where the hips face, its back half under the pelvis."""
    pelvis = joints_m[:, INDEX["body_center"]]
    sitting = pelvis[:, 2] < SITTING_DROP * hip_height_m
    if sitting.sum() < SITTING_S * fps:
        return None
    left = joints_m[sitting, INDEX["l_hip"], :2] - joints_m[sitting, INDEX["r_hip"], :2]
    left = np.median(left, 0)
    yaw = float(np.arctan2(-left[0], left[1]))            # forward = left turned a quarter clockwise
    at = np.median(pelvis[sitting], 0)
    return Seat(at[:2], float(at[2] - SEAT_BELOW_HIP_M), yaw).moved(forward_m=0.5 * SEAT_HALF_M)


def in_use(seat, pelvis_m, margin_m=0.15):
    """(T,) bool: the frames whose pelvis (T, 3) sits on `seat` (over its top, near its height)."""
    if seat is None:
        return np.zeros(len(pelvis_m), bool)
    rel = pelvis_m[:, :2] - seat.centre_xy_m
    over = (np.abs(rel @ seat.forward) < seat.half_m + margin_m) & (np.abs(rel @ seat.left) < seat.half_m + margin_m)
    return over & (np.abs(pelvis_m[:, 2] - seat.target_m()[2]) < 0.15)


def features(seat, pelvis_m):
    """The seat as the policy sees it, relative to the pelvis (N_FEATURES): where the target zone is,
    which way the seat faces, its height, and 1 (0 and zeros where there is no seat)."""
    if seat is None:
        return np.zeros(N_FEATURES, np.float32)
    return np.concatenate([seat.target_m() - pelvis_m, [np.cos(seat.yaw), np.sin(seat.yaw), seat.height_m, 1.0]]
                          ).astype(np.float32)


def seat_of(people, p):
    """Person p's chair in the world (world.people.People) as a Seat, None where nobody sits."""
    return Seat.from_world(people.chairs, p) if people.chairs is not None else None


def reward(seat, pelvis_m, pelvis_forward_xy, com_m):
    """r_scene and its terms for a character on `seat`."""
    d = pelvis_m - seat.target_m()
    forward = pelvis_forward_xy / max(np.linalg.norm(pelvis_forward_xy), 1e-9)
    com = com_m[:2] - (seat.centre_xy_m - 0.25 * seat.half_m * seat.forward)
    terms = {"dist": np.exp(-ALPHA_SCENE["dist"] * float(d @ d)),
             "align": np.exp(-ALPHA_SCENE["align"] * (1.0 - float(forward @ seat.forward))),
             "com": np.exp(-ALPHA_SCENE["com"] * float(com @ com))}
    return sum(W_SCENE[k] * terms[k] for k in W_SCENE), terms


def training_seat(seat, rng):
    """A seat drawn around the first estimate, for one training episode."""
    f, lft, h = rng.uniform(-1, 1, 3) * TRAIN_JITTER_M
    return seat.moved(f, lft, h)


def candidates(seat):
    """The seats scene fitting chooses among; the middle one is `seat`."""
    return [seat.moved(f, lft, h) for f in FIT_GRID_M[0] for lft in FIT_GRID_M[1] for h in FIT_GRID_M[2]]


def fit_by_returns(seat, returns):
    """e* among the candidates around `seat` by Σ_n f_n(e) estimated by playing: `returns(e)` the
    reward the windows' policies collect played in turn on seat e, each window from where the last
    left the character (Σ_n V(s(t_{n−1}), e) − V(s(t_n), e) of the policies, sampled). Returns (e*,
    its sum, the first estimate's)."""
    options = candidates(seat)
    total = np.array([returns(e) for e in options])
    best = int(np.argmax(total))
    return options[best], float(total[best]), float(total[len(options) // 2])


def fit_by_critic(seat, windows):
    """The same by the windows' learned critics: windows [(value(obs batch) -> values, states at the
    window's start and end as (state obs without the seat, pelvis (3,)))]. Returns (e*, its sum,
    the first estimate's)."""
    options = candidates(seat)

    def score(values, state, seats):
        obs, pelvis = state
        return values(np.stack([np.concatenate([obs, features(e, pelvis)]) for e in seats]))

    total = sum(score(values, start, options) - score(values, end, options) for values, start, end in windows)
    best = int(np.argmax(total))
    return options[best], float(total[best]), float(total[len(options) // 2])
