"""Seeded procedural crowds on real body sizes: `mafia`, `ultimatum`, `haggling`, `walk`, `groups`,
`mingle` on the dome's floor, and `street`, a crowd walking over an open area (the drones' world).

Motion is written as smooth functions of continuous time (sums of a few sinusoids, walking phase from
the distance travelled), so one scene sampled at 10, 2 or 1 fps shows the same people doing the same
things. Everything is vectorised over (time, person). No one walks through another: at every instant
people closer than PERSONAL_SPACE_CM are pushed apart (a function of that instant's positions alone,
so the sampling rate still changes nothing).
"""

import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..skeleton import INDEX, J
from . import gait
from .chairs import HIP_ABOVE_SEAT_CM, SEAT_AHEAD_CM, chairs_under, draw_seat_drops
from .people import People, body_sizes_cm, load_panoptic_poses

SCENES = ("mafia", "ultimatum", "haggling", "walk", "groups", "mingle", "street")
# people who sit on chairs throughout, as the Panoptic mafia game is played (its haggling and
# ultimatum sequences are played standing)
SEATED_SCENES = ("mafia",)
# None: drawn per seed from CROWD_SIZES
DEFAULT_PEOPLE = {"mafia": 7, "ultimatum": 7, "haggling": 3, "walk": 5, "groups": 7, "mingle": None, "street": 12}
STREET_AREA_M = 12.0
CROWD_SIZES = (4, 9)                 # a drawn crowd: this many people or more, fewer than the second
PERSONAL_SPACE_CM = 55.0             # floor distance between two people's centres, at least
MAX_PEOPLE = 40
SCENE_HELP = " | ".join(SCENES) + " | panoptic:DIR | panoptic-video:DIR"  # what --scene takes, for every command's help
UP = np.array([0.0, -1.0, 0.0])  # Panoptic: y points down, the floor is y = 0


def make_people(scene, frames, fps=10.0, people=None, seed=0, area_m=STREET_AREA_M):
    """People for a scene name or `panoptic:DIR` (real frames); `area_m` the side of the street's floor."""
    if scene.startswith("panoptic-video:"):  # a recorded sequence folder: its 3D poses are the truth
        scene = "panoptic:" + str(Path(scene.split(":", 1)[1]) / "hdPose3d_stage1_coco19")
    if scene.startswith("panoptic:"):
        real = load_panoptic_poses(scene.split(":", 1)[1], fps=fps, frames=frames)
        if people is not None:
            real = People(real.joints_cm[:, :people], real.valid[:, :people], real.ids[:people], fps)
        return real
    if scene not in SCENES:
        raise InputError(f"--scene {scene!r}: expected one of {', '.join(SCENES)} or panoptic:DIR")
    rng = np.random.default_rng([seed, zlib.crc32(scene.encode())])
    n = people if people is not None else DEFAULT_PEOPLE[scene]
    if n is None:   # a crowd of its own size each seed
        n = int(np.random.default_rng([seed, zlib.crc32(b"crowd")]).integers(*CROWD_SIZES))
    if not 1 <= n <= MAX_PEOPLE:
        raise InputError(f"--people {n}: expected 1 to {MAX_PEOPLE} people (a dome's floor holds no more "
                         f"{PERSONAL_SPACE_CM:g} cm apart)")
    if frames < 1:
        raise InputError(f"--frames {frames}: expected at least 1")
    t = np.arange(frames) / fps
    state = rng.bit_generator.state   # the avoidance and the feet replay the paths on their own grid
    roots = _ROOTS[scene] if scene != "street" else lambda rng, t, n: _street(rng, t, n, 50.0 * area_m)
    root, heading, activity = roots(rng, t, n)
    after = rng.bit_generator.state

    def roots_at(times):
        rng.bit_generator.state = state
        return roots(rng, times, n)[:2]

    offsets, grid, grid_root, grid_heading = keep_apart(roots_at, t)
    root = root + offsets
    rng.bit_generator.state = after
    # each sitter's chair at their place, facing the circle's centre
    seats = (root[0], _facing(root[0], 0.0), draw_seat_drops(seed, n)) if scene in SEATED_SCENES else None
    joints, contacts, chairs = _bodies(rng, t, root, heading, activity, grid, grid_root, grid_heading, seats)
    return People(joints, np.ones((frames, n, J), bool), np.arange(n), fps, contacts, chairs)


def shift_floor(people, max_cm, seed):
    """The same people moved together by one seeded floor offset, uniform in a disk of `max_cm`:
    a training scene placed anywhere on the floor, so that no one rig fits every scene."""
    rng = np.random.default_rng([seed, zlib.crc32(b"shift")])
    radius, angle = max_cm * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
    offset = np.array([radius * np.cos(angle), 0.0, radius * np.sin(angle)])
    chairs = people.chairs.moved(offset) if people.chairs is not None else None
    return People(people.joints_cm + offset, people.valid, people.ids, people.fps, people.contacts, chairs)


# --- root trajectories: (T, P, 2) floor position (x, z) cm, (T, P) heading rad, gesture activity -----
def _smooth(rng, t, shape, amplitude, freq_hz=(0.05, 0.4), terms=3):
    """A smooth random signal of `shape` + time, sum of sinusoids; zero mean, about `amplitude` peak."""
    f = rng.uniform(*freq_hz, size=(terms,) + shape)
    phase = rng.uniform(0, 2 * np.pi, size=(terms,) + shape)
    wave = np.sin(2 * np.pi * f[..., None] * t + phase[..., None]).sum(0) / np.sqrt(terms)
    return amplitude * np.moveaxis(wave, -1, 0)


def _facing(root, target):
    d = target - root
    return np.arctan2(d[..., 1], d[..., 0])


def _circle(rng, t, n, radius, jitter):
    angle = 2 * np.pi * (np.arange(n) + rng.uniform(-0.15, 0.15, n)) / n + rng.uniform(0, 2 * np.pi)
    home = radius * np.stack([np.cos(angle), np.sin(angle)], -1)
    root = home + _smooth(rng, t, (n, 2), jitter)
    return root


def _mafia(rng, t, n):
    # seated, in a circle wide enough for everyone's chair (65 cm a seat): a sitter shifts on the
    # chair by a centimetre or two, and turns to whoever speaks
    root = _circle(rng, t, n, radius=max(rng.uniform(95, 115), 65.0 * n / (2 * np.pi)), jitter=1.5)
    heading = _facing(root, 0.0) + _smooth(rng, t, (n,), 0.6)
    return root, heading, np.full(n, 1.0)


def _haggling(rng, t, n):
    root = _circle(rng, t, n, radius=rng.uniform(45, 60), jitter=5.0)
    heading = _facing(root, 0.0) + _smooth(rng, t, (n,), 0.4)
    return root, heading, np.full(n, 1.2)


def _ultimatum(rng, t, n):
    # Two groups on either side; people walk over to the other group now and then.
    groups = np.array([[-90.0, 0.0], [90.0, 0.0]]) @ _rot2(rng.uniform(0, np.pi))
    side = np.arange(n) % 2
    slot = np.arange(n) // 2
    spots = groups[side] + 45 * np.stack([np.cos(slot * 2.1), np.sin(slot * 2.1)], -1)
    other = groups[1 - side] + 45 * np.stack([np.cos(slot * 2.1 + 1), np.sin(slot * 2.1 + 1)], -1)
    period = rng.uniform(8, 16, n)
    phase = rng.uniform(0, 1, n)
    s = ((t[:, None] / period + phase) % 1.0)  # each person: stay, walk over, stay, walk back
    walk = np.clip((np.abs(2 * s - 1) - 0.35) / 0.3, 0, 1)
    walk = walk * walk * (3 - 2 * walk)  # smoothstep
    root = spots + walk[..., None] * (other - spots) + _smooth(rng, t, (n, 2), 4.0)
    velocity = np.gradient(root, t, axis=0) if len(t) > 1 else np.zeros_like(root)
    moving = np.linalg.norm(velocity, axis=-1) > 20
    centre = np.where(walk[..., None] < 0.5, groups[side], groups[1 - side])
    heading = np.where(moving, np.arctan2(velocity[..., 1], velocity[..., 0]), _facing(root, centre))
    return root, heading + _smooth(rng, t, (n,), 0.3), np.full(n, 0.8)


def _walk(rng, t, n):
    # Each person paces back and forth along a chord through the capture area.
    angle = rng.uniform(0, np.pi, n)
    offset = rng.uniform(-80, 80, n)
    half = np.sqrt(np.maximum(170 ** 2 - offset ** 2, 60 ** 2))
    speed = rng.uniform(90, 140, n)  # cm/s
    s = (t[:, None] * speed / (4 * half) + rng.uniform(0, 1, n)) % 1.0   # a lap is 4 half-chords
    u = half * (1 - 2 * np.abs(2 * s - 1))  # triangle wave along the chord
    d = np.stack([np.cos(angle), np.sin(angle)], -1)
    normal = np.stack([-d[:, 1], d[:, 0]], -1)
    root = u[..., None] * d + offset[:, None] * normal
    forward = np.where((s < 0.5)[..., None], d, -d)
    heading = np.arctan2(forward[..., 1], forward[..., 0])
    return root, heading, np.full(n, 0.5)


def _groups(rng, t, n):
    # Two or three conversation groups, each placed at random on the floor; nobody changes group,
    # so which rig sees everyone best depends on where the groups stand.
    k = min(n, int(rng.integers(2, 4)))
    centre = rng.uniform(-100, 100, (k, 2))
    member = np.arange(n) % k
    size = np.bincount(member, minlength=k)[member]
    seat = np.arange(n) // k
    angle = 2 * np.pi * seat / size + rng.uniform(0, 2 * np.pi, k)[member]
    radius = np.where(size > 1, rng.uniform(35, 55, k)[member], 0.0)
    home = centre[member] + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    root = home + _smooth(rng, t, (n, 2), 5.0)
    heading = _facing(root, centre[member]) + _smooth(rng, t, (n,), 0.5)
    return root, heading, np.full(n, 1.0)


def _mingle(rng, t, n):
    # Groups that form and part: three spots on the floor that drift; each person stays with one a
    # while, then walks over to another. The schedule is drawn up front (a fixed number of moves), so
    # it is the same whatever the frames and the rate.
    k, moves = 3, 48
    spots = rng.uniform(-110, 110, (k, 2)) + _smooth(rng, t, (k, 2), 40.0, (0.01, 0.05))     # (T, k, 2)
    dwell = rng.uniform(4.0, 12.0, (n, moves))
    start = np.cumsum(dwell, 1) - rng.uniform(0, 12.0, (n, 1))                             # (n, moves)
    group = (rng.integers(0, k, n)[:, None] + np.cumsum(rng.integers(1, k, (n, moves)), 1)) % k
    group = np.concatenate([group[:, :1], group], 1)                                       # before the first move
    angle = rng.uniform(0, 2 * np.pi, n)
    seat = 45.0 * np.stack([np.cos(angle), np.sin(angle)], -1)                              # (n, 2) where in a group
    walk_s = 3.0
    index = (t[:, None, None] >= start[None]).sum(-1)                                      # (T, n) moves made
    since = t[:, None] - np.where(index > 0, start[np.arange(n), np.maximum(index - 1, 0)], -np.inf)
    blend = np.clip(since / walk_s, 0, 1)
    blend = blend * blend * (3 - 2 * blend)
    now = group[np.arange(n), index]
    before = group[np.arange(n), np.maximum(index - 1, 0)]
    T = len(t)
    at_now = spots[np.arange(T)[:, None], now] + seat
    at_before = spots[np.arange(T)[:, None], before] + seat
    root = at_before + blend[..., None] * (at_now - at_before) + _smooth(rng, t, (n, 2), 4.0)
    velocity = np.gradient(root, t, axis=0) if T > 1 else np.zeros_like(root)
    moving = np.linalg.norm(velocity, axis=-1) > 20
    centre = spots[np.arange(T)[:, None], now]
    heading = np.where(moving, np.arctan2(velocity[..., 1], velocity[..., 0]), _facing(root, centre))
    return root, heading + _smooth(rng, t, (n,), 0.3), np.full(n, 0.9)


def _street(rng, t, n, half_cm, legs=64):
    """A crowd walking over a floor of half-side half_cm: each person walks from goal to goal (drawn
    over the whole floor) at their own pace and waits a little at each; person 0, the target, walks
    from one side of the floor to the other and back, crossing all of it. The schedule is drawn up
    front, so positions are a function of time alone."""
    inner = half_cm - 60.0
    goals = rng.uniform(-inner, inner, (n, legs, 2))
    side = np.where(np.arange(legs) % 2 == 0, 1.0, -1.0) * rng.choice([-1.0, 1.0])
    goals[0, :, 0] = side * rng.uniform(0.8 * inner, inner, legs)        # across, edge to edge
    start = rng.uniform(-inner, inner, (n, 1, 2))
    start[0, 0, 0] = -goals[0, 0, 0]
    points = np.concatenate([start, goals], 1)                                     # (n, legs + 1, 2)
    speed = rng.uniform(100.0, 150.0, (n, 1))                                      # cm/s
    walk_s = np.linalg.norm(np.diff(points, axis=1), axis=-1) / speed              # (n, legs)
    wait_s = rng.uniform(0.0, 2.0, (n, legs))
    wait_s[0] = rng.uniform(0.0, 0.5, legs)
    arrive = np.cumsum(walk_s + wait_s, 1) - wait_s                                # reaching goal k
    leave = np.concatenate([np.zeros((n, 1)), (arrive + wait_s)[:, :-1]], 1)       # leaving for goal k
    k = np.clip((t[:, None, None] >= leave[None]).sum(-1) - 1, 0, legs - 1)        # (T, n) the leg under way
    who = np.arange(n)
    s = np.clip((t[:, None] - leave[who, k]) / walk_s[who, k], 0.0, 1.0)
    s = s * s * (3 - 2 * s)                                                        # ease in and out
    a, b = points[who, k], points[who, k + 1]
    root = a + s[..., None] * (b - a)
    d = b - a
    heading = np.arctan2(d[..., 1], d[..., 0])
    return root, heading, np.full(n, 0.3)


def avoidance_offsets(root, dt_s, space_cm=PERSONAL_SPACE_CM, return_per_s=0.5, rounds=4):
    """Offsets (G, P, 2) that keep people at least space_cm apart along floor paths `root` (G, P, 2)
    sampled every dt_s: a step at a time, a pair too close is pushed apart along the line between
    them (half the overlap each, a few relaxation rounds), and each offset eases back to zero at
    return_per_s. Stepped in time, so two people who meet step around each other instead of jumping
    through; a loop over time steps because each depends on the last."""
    G, P = root.shape[:2]
    offsets = np.zeros_like(root)
    if P < 2:
        return offsets
    i, j = np.triu_indices(P, 1)
    fallback = np.stack([np.cos(np.arange(len(i))), np.sin(np.arange(len(i)))], -1)   # pairs that coincide
    offset = np.zeros((P, 2))
    for g in range(G):
        pos = root[g] + offset
        for _ in range(rounds):
            d = pos[j] - pos[i]
            dist = np.linalg.norm(d, axis=-1)
            overlap = np.clip(space_cm - dist, 0, None)
            if not overlap.any():
                break
            away = np.where(dist[:, None] > 1e-6, d / np.maximum(dist, 1e-6)[:, None], fallback)
            push = 0.5 * overlap[:, None] * away
            np.add.at(pos, j, push)
            np.add.at(pos, i, -push)
        offset = (pos - root[g]) * (1 - return_per_s * dt_s)
        offsets[g] = pos - root[g]
    return offsets


AVOID_DT_S = gait.GRID_S


def keep_apart(roots_at, t):
    """Offsets (T, P, 2) at times t that keep floor paths from roots_at(times) -> (paths, headings)
    from walking through one another: the avoidance is stepped on a fixed grid of AVOID_DT_S from
    time 0 and sampled at t, so the same scene at any rate moves the same. Also returns the grid, the
    avoiding paths on it and the headings, for the feet."""
    grid = np.arange(0.0, t[-1] + 2 * AVOID_DT_S, AVOID_DT_S)
    paths, headings = roots_at(grid)
    offsets = avoidance_offsets(paths, AVOID_DT_S)
    return gait.sample(grid, offsets, t), grid, paths + offsets, headings


_ROOTS = {"mafia": _mafia, "ultimatum": _ultimatum, "haggling": _haggling, "walk": _walk, "groups": _groups,
          "mingle": _mingle}


def _rot2(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


# --- bodies ----------------------------------------------------------------------------------------
def _bodies(rng, t, root, heading, activity, grid, grid_root, grid_heading, seats=None):
    """coco19 joints (T, P, 19, 3) from floor positions, headings and gesture activity, the feet's
    true floor contacts (T, P, 4) in END_EFFECTORS order (hands never touch anything here), and the
    chairs (None where nobody sits). With `seats` (each person's place (P, 2), the way their chair
    faces (P,) and its seat's drop below level thighs (P,)), everyone sits on a chair made for them
    there: the pelvis on the seat, the legs the chair's way (the feet flat on the floor, still, under
    the knees), the upper body turning with the heading."""
    T, n = heading.shape
    size = body_sizes_cm()
    scale = rng.normal(1.0, 0.05, n)  # people differ in height by ~5 %
    L = {k: v * scale for k, v in size.items()}
    fwd = np.stack([np.cos(heading), np.zeros_like(heading), np.sin(heading)], -1)
    left = np.cross(UP, fwd)
    up = np.broadcast_to(UP, fwd.shape)

    velocity = np.gradient(root, t, axis=0) if T > 1 else np.zeros_like(root)
    speed = np.linalg.norm(velocity, axis=-1)
    gait_amount = np.clip(speed / 100.0, 0, 1)  # 0 standing .. 1 brisk walk
    dt = np.diff(t, prepend=t[0])
    phase = 2 * np.pi * np.cumsum(speed * dt[:, None], axis=0) / (1.4 * 100 * scale) + rng.uniform(0, 2 * np.pi, n)

    def limb(swing, abduct, side):
        """Unit limb direction: hanging down, swung forward by `swing`, out to `side` by `abduct`."""
        ca = np.cos(abduct)[..., None]
        return (-up * (np.cos(swing)[..., None] * ca) + fwd * (np.sin(swing)[..., None] * ca)
                + side * np.sin(abduct)[..., None])

    # Legs: feet planted on the floor by the stepping controller, knees between; the pelvis sits
    # lower when walking, and the torso sways a little from side to side.
    grid_left = np.stack([-np.sin(grid_heading), np.cos(grid_heading)], -1)     # (x, z) of `left`
    feet, lift, planted = gait.footsteps(grid, grid_root, grid_left, L["hip_half"])
    feet, lift = gait.sample(grid, feet, t), gait.sample(grid, lift, t)
    planted = gait.sample(grid, planted.astype(float), t) > 0.5
    sway = _smooth(rng, t, (n,), 0.05)
    ground = np.stack([root[..., 0], np.zeros((T, n)), root[..., 1]], -1)
    stride = np.clip(speed / 100.0, 0, 2)      # longer steps at speed: a lower pelvis reaches them
    hip_height = gait.ANKLE_CM + (L["thigh"] + L["shin"]) * (0.97 - 0.05 * stride)
    lean = 0.08 * gait_amount + _smooth(rng, t, (n,), 0.08)
    pelvis = ground + up * hip_height[..., None]
    leg_fwd, leg_left, chairs = fwd, left, None
    if seats is not None:   # the seat under level thighs: the knees, less the hips' height above a seat
        place, yaw, drop = seats
        chairs = chairs_under(place, yaw, gait.ANKLE_CM + L["shin"] - HIP_ABOVE_SEAT_CM - drop)
        pelvis = ground + up * (chairs.height_cm + HIP_ABOVE_SEAT_CM)[None, :, None]
        leg_fwd, leg_left = np.broadcast_to(chairs.forward(), fwd.shape), np.broadcast_to(chairs.left(), fwd.shape)
        seat_back = chairs.centre_cm - chairs.forward() * SEAT_AHEAD_CM      # where the pelvis sits
    joints = np.zeros((T, n, J, 3))
    joints[:, :, INDEX["body_center"]] = pelvis
    for k, (name, sign) in enumerate((("l", 1), ("r", -1))):
        hip = pelvis + leg_left * sign * L["hip_half"][None, :, None]
        if chairs is None:
            ankle = np.stack([feet[..., k, 0], -(gait.ANKLE_CM + lift[..., k]), feet[..., k, 1]], -1)
        else:   # a sitter's feet rest a thigh's length ahead of the pelvis, under the knees
            ankle = seat_back + chairs.forward() * L["thigh"][:, None] + chairs.left() * sign * \
                L["hip_half"][:, None]
            ankle = np.broadcast_to(ankle * [1, 0, 1] + UP * gait.ANKLE_CM, hip.shape)
        knee, ankle = gait.knees(hip, ankle, leg_fwd, L["thigh"][None, :], L["shin"][None, :])
        joints[:, :, INDEX[f"{name}_hip"]] = hip
        joints[:, :, INDEX[f"{name}_knee"]] = knee
        joints[:, :, INDEX[f"{name}_ankle"]] = ankle
    contacts = np.zeros((T, n, 4), bool)
    contacts[..., :2] = planted if chairs is None else True

    # Torso, leaning forward a little when walking or listening.
    spine = up * np.cos(lean)[..., None] + fwd * np.sin(lean)[..., None] + left * sway[..., None]  # up, tilted
    neck = pelvis + spine * L["torso"][None, :, None]
    joints[:, :, INDEX["neck"]] = neck

    # Arms: talking gestures (raised forearms, pointing) and arm swing when walking.
    gesture = activity[None, :] * (0.5 + 0.5 * np.sin(_smooth(rng, t, (n,), 2.0, (0.02, 0.1))))
    for name, sign, walk_phase in (("l", 1, np.pi), ("r", -1, 0.0)):
        side = left * sign
        shoulder = neck - spine * 4.0 + side * L["shoulder_half"][None, :, None]
        swing = (0.35 * gait_amount * np.sin(phase + walk_phase)
                 + gesture * (0.5 + 0.45 * _smooth(rng, t, (n,), 1.0, (0.1, 0.6))))
        abduct = 0.15 + gesture * np.abs(_smooth(rng, t, (n,), 0.5, (0.1, 0.5)))
        elbow_flex = 0.2 + gesture * (0.9 + 0.6 * _smooth(rng, t, (n,), 1.0, (0.15, 0.7)))
        elbow = shoulder + limb(swing, abduct, side) * L["upper_arm"][None, :, None]
        wrist = elbow + limb(swing + elbow_flex, abduct * 0.5, side) * L["forearm"][None, :, None]
        joints[:, :, INDEX[f"{name}_shoulder"]] = shoulder
        joints[:, :, INDEX[f"{name}_elbow"]] = elbow
        joints[:, :, INDEX[f"{name}_wrist"]] = wrist

    # Head: nods and looks around; nose, eyes and ears on a rigid head.
    yaw = _smooth(rng, t, (n,), 0.5, (0.1, 0.5))
    nod = 0.25 + _smooth(rng, t, (n,), 0.2, (0.1, 0.5))
    look = fwd * np.cos(yaw)[..., None] + left * np.sin(yaw)[..., None]
    head_left = np.cross(UP, look)
    head_up = up * np.cos(nod)[..., None] - look * np.sin(nod)[..., None]
    face = look * np.cos(nod)[..., None] + up * np.sin(nod)[..., None]
    h = L["head"][None, :, None] / 23.0  # offsets below measured on a 23 cm neck-nose head
    nose = neck + head_up * 18.0 * h + face * 13.0 * h
    joints[:, :, INDEX["nose"]] = nose
    for name, sign in (("l", 1), ("r", -1)):
        joints[:, :, INDEX[f"{name}_eye"]] = nose + (head_up * 3.5 - face * 2.0 + head_left * sign * 3.2) * h
        joints[:, :, INDEX[f"{name}_ear"]] = nose + (head_up * 1.5 - face * 9.5 + head_left * sign * 7.5) * h
    return joints, contacts, chairs
