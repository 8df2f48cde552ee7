"""Feet that stand on the floor: a stepping controller for the procedural people, and the knees that
reach them.

A foot stays where it was put (a planted foot does not slide) until the point under its hip has
moved too far from it, and then it steps: it lifts, swings to where that point will be when it lands,
and is planted again; the two feet take turns. Stepped on a fixed time grid from time 0 (like the
crowd's avoidance), so the same scene sampled at any rate puts the same feet in the same places. The
planted phases are the world's true foot contacts, the truth that contact estimation is scored on.
"""

import numpy as np

GRID_S = 0.05             # the controller's time step
STEP_S = 0.3              # a swing, lift to landing
LEAD_S = 0.25             # a step lands this far ahead of the hip's path (in time at its speed)
MAX_LEAD_CM = 40.0
STEP_AT_CM = 12.0         # a foot steps when it is this far from where it would stand now
MIN_PLANTED_S = 0.1       # a landed foot stays at least this long before stepping again
LIFT_CM = 7.0             # the highest point of a swing, above standing
ANKLE_CM = 8.0            # ankle joint above the floor when the foot is flat


def footsteps(grid_s, ground_cm, left, hip_half_cm):
    """Feet over a floor path. `ground_cm` (G, P, 2) the point under the pelvis (x, z) on the grid
    `grid_s` (G,), `left` (G, P, 2) the floor direction to the person's left, `hip_half_cm` (P,).
    Returns (feet (G, P, 2, 2) floor positions of the left and right foot, lift (G, P, 2) height of
    each above standing in cm, planted (G, P, 2) bool). A loop over the grid: each step depends on
    the last; vectorised over people and feet."""
    G, P = ground_cm.shape[:2]
    side = np.array([1.0, -1.0])                                            # left, right
    velocity = np.gradient(ground_cm, grid_s, axis=0) if G > 1 else np.zeros_like(ground_cm)
    lead = velocity * LEAD_S
    norm = np.linalg.norm(lead, axis=-1, keepdims=True)
    lead = lead * np.minimum(1.0, MAX_LEAD_CM / np.maximum(norm, 1e-9))
    # where each foot would stand now: under its hip, a little ahead when walking
    home = ground_cm[:, :, None] + side[:, None] * left[:, :, None] * hip_half_cm[None, :, None, None]
    ahead = home + lead[:, :, None]
    feet = np.zeros((G, P, 2, 2))
    lift = np.zeros((G, P, 2))
    planted = np.ones((G, P, 2), bool)
    foot = home[0].copy()
    start, aim = foot.copy(), foot.copy()
    swing_left = np.zeros((P, 2))             # time left in the swing under way, 0: planted
    since = np.full((P, 2), MIN_PLANTED_S)     # time since landing
    steps = max(1, int(round(STEP_S / GRID_S)))
    for g in range(G):
        swinging = swing_left > 0
        # a planted foot steps when it is far from home and the other foot is down and settled
        other_down = ~swinging[:, ::-1]
        far = np.linalg.norm(ahead[g] - foot, axis=-1)
        go = ~swinging & other_down & (since >= MIN_PLANTED_S) & (far > STEP_AT_CM)
        both = go[:, 0] & go[:, 1]
        go[both, np.argmin(far[both], axis=-1)] = False                     # the farther one goes first
        # a step heads for where its hip will be when it lands
        start[go] = foot[go]
        aim[go] = ahead[min(G - 1, g + steps)][go]
        swing_left[go] = steps * GRID_S
        swinging = swing_left > 0
        done = np.clip(1.0 - swing_left / (steps * GRID_S), 0.0, 1.0)
        s = done * done * (3 - 2 * done)
        foot = np.where(swinging[..., None], start + s[..., None] * (aim - start), foot)
        lift[g] = np.where(swinging, LIFT_CM * np.sin(np.pi * done), 0.0)
        feet[g] = foot
        planted[g] = ~swinging
        swing_left = np.maximum(0.0, swing_left - GRID_S)
        landed = swinging & (swing_left <= 1e-9)
        since = np.where(landed, 0.0, since + GRID_S)
    return feet, lift, planted


def sample(grid_s, values, t):
    """`values` (G, ...) on the grid, linearly interpolated at times t."""
    at = np.clip(np.asarray(t) / GRID_S, 0, len(grid_s) - 1)
    lo = np.floor(at).astype(int)
    hi = np.minimum(lo + 1, len(grid_s) - 1)
    w = (at - lo).reshape((-1,) + (1,) * (values.ndim - 1))
    return (1 - w) * values[lo] + w * values[hi]


def knees(hip, ankle, forward, thigh, shin):
    """Knee positions of two-bone legs from hips and ankles (..., 3), bending towards `forward`;
    an ankle out of reach is brought in along the leg (returned too). `thigh`, `shin` broadcast."""
    d = ankle - hip
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    reach = (thigh + shin)[..., None] * 0.999
    ankle = np.where(dist > reach, hip + d * reach / np.maximum(dist, 1e-9), ankle)
    d = ankle - hip
    dist = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
    u = d / dist
    w = forward - (forward * u).sum(-1, keepdims=True) * u            # forward, square to the leg
    w = w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-9)
    a, b = thigh[..., None], shin[..., None]
    cos = np.clip((a * a + dist * dist - b * b) / (2 * a * dist), -1.0, 1.0)
    knee = hip + a * (cos * u + np.sqrt(1 - cos * cos) * w)
    return knee, ankle
