"""Open space: camera drones over a walking crowd, placed on a virtual dome that follows one target.

As in the MAO-Pose paper's drone experiment, the viewpoints are a sphere centred on the target's last
estimate, so the same agents, Consensus and services choose among them as they do on the dome; here
the drones then fly to the chosen viewpoints within their speed and acceleration limits (an
Active3DPose-like camera: 90 degrees across, gimballed at the target), and what they image is taken
from where they are, not where they were sent. Positions are in cm, Panoptic's frame (y down, the
floor y = 0, the area centred on x = z = 0).

Anchors: `target` (the virtual dome, moving with the target's estimate), `area` (a fixed dome over
the area's centre) and `edges` (fixed stations round the area's edge) for the fixed baselines.
"""

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .. import dome as dome_mod
from ..errors import InputError
from ..skeleton import INDEX
from .simulation import Rig, Shot, World

ANCHORS = ("target", "area", "edges")
EDGE_STATIONS = 16          # stations round the area's edge the fixed rig takes its drones from
EDGE_HEIGHT_CM = 300.0      # Active3DPose's fixed cameras: 3 m up
AREA_DOME_ELEVATION_DEG = (12.0, 34.0)
LOOK_HEIGHT_CM = 100.0      # a fixed camera aims at the area's centre this high


@dataclass(frozen=True)
class DroneConfig:
    area_m: float = 12.0                    # the floor is area_m x area_m
    target: int = 0                         # the crowd's person the virtual dome follows
    fov_deg: float = 90.0                   # horizontal field of view
    resolution_px: tuple = (1280, 720)
    radius_cm: float = 350.0                # the virtual dome's radius
    elevation_deg: tuple = (22.0, 58.0)     # its band of elevations above its centre
    dome_grid: tuple = (12, 4)              # its azimuths x elevations
    centre_height_cm: float = 100.0         # its centre above the floor, under the target's estimate
    height_cm: tuple = (230.0, 600.0)       # a drone flies no lower (over the tallest heads), no higher
    margin_cm: float = 200.0                # how far beyond the floor's edge a drone may fly
    max_speed_cm_s: float = 400.0
    max_accel_cm_s2: float = 800.0
    clearance_people_cm: float = 60.0       # nearer to a person's joint than this is a collision
    clearance_drones_cm: float = 100.0      # nearer to another drone than this is a collision

    def as_dict(self):
        return asdict(self)

    @property
    def K(self):
        w, h = self.resolution_px
        f = 0.5 * w / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])

    @classmethod
    def from_overrides(cls, text):
        """`key=value,...` (a range as `low:high`, a size as `WxH`) over the defaults."""
        changes = {}
        kinds = {f.name: f.default for f in fields(cls)}
        for item in filter(None, (s.strip() for s in (text or "").split(","))):
            key, _, value = item.partition("=")
            if key not in kinds or not value:
                raise InputError(f"--drones {item!r}: expected key=value with key one of {', '.join(kinds)}")
            default = kinds[key]
            try:
                if isinstance(default, tuple):
                    parts = value.lower().replace("x", ":").split(":")
                    changes[key] = tuple(type(d)(p) for d, p in zip(default, parts, strict=True))
                else:
                    changes[key] = type(default)(value)
            except ValueError:
                raise InputError(f"--drones {item!r}: expected {type(default).__name__} "
                                 f"{'values as low:high or WxH' if isinstance(default, tuple) else ''}".rstrip())
        return replace(cls(), **changes)

    def check(self, n_drones, people):
        """One line for limits no run can keep."""
        if self.area_m * 100 < 2 * self.radius_cm:
            raise InputError(f"--drones area_m={self.area_m:g}: the virtual dome (radius {self.radius_cm / 100:g} m) "
                             f"does not fit on the floor; expected area_m of {2 * self.radius_cm / 100:g} or more")
        if n_drones > EDGE_STATIONS:
            raise InputError(f"--cameras {n_drones}: too many drones for the fixed rig's {EDGE_STATIONS} stations "
                             f"round a {self.area_m:g} m area")
        low, high = self.height_cm
        el = np.radians(self.elevation_deg)
        lowest = self.centre_height_cm + self.radius_cm * np.sin(el[0])
        highest = self.centre_height_cm + self.radius_cm * np.sin(el[1])
        if not 0 < low < high:
            raise InputError(f"--drones height_cm={low:g}:{high:g}: expected 0 < low < high")
        if lowest < low or highest > high:
            raise InputError(f"--drones: the virtual dome's viewpoints are {lowest:.0f} to {highest:.0f} cm above the "
                             f"floor, outside the heights a drone may fly ({low:g} to {high:g} cm): no drone "
                             "could reach them; change elevation_deg, radius_cm or height_cm")
        if self.max_speed_cm_s <= 0 or self.max_accel_cm_s2 <= 0:
            raise InputError("--drones: max_speed_cm_s and max_accel_cm_s2 must be above 0")
        if not 0 <= self.target < people:
            raise InputError(f"--drones target={self.target}: the crowd has people 0 to {people - 1}")
        if not 10 <= self.fov_deg <= 170:
            raise InputError(f"--drones fov_deg={self.fov_deg:g}: expected 10 to 170 degrees")


def virtual_dome(config):
    """The viewpoints round a target standing at the floor's centre (the dome a planner sees)."""
    centre = np.array([0.0, -config.centre_height_cm, 0.0])
    pos = dome_mod.sphere_positions(*config.dome_grid, config.radius_cm, centre, config.elevation_deg)
    return dome_mod.from_positions(pos, centre, config.K, config.resolution_px)


def area_dome(config):
    """A fixed dome over the area's centre, wide enough to hold the whole floor in view."""
    half = 50.0 * config.area_m
    radius = math.hypot(half, half)
    centre = np.array([0.0, -LOOK_HEIGHT_CM, 0.0])
    pos = dome_mod.sphere_positions(config.dome_grid[0], config.dome_grid[1], radius, centre, AREA_DOME_ELEVATION_DEG)
    pos[:, 1] = -np.clip(-pos[:, 1], *config.height_cm)
    return dome_mod.from_positions(pos, centre, config.K, config.resolution_px, center_cm=centre)


def edge_stations(config):
    """EDGE_STATIONS stations evenly round the floor's edge, EDGE_HEIGHT_CM up, aimed at its centre."""
    half = 50.0 * config.area_m
    s = (np.arange(EDGE_STATIONS) + 0.5) / EDGE_STATIONS * 8 * half   # distance along the square's edge
    side, along = np.divmod(s, 2 * half)
    along = along - half
    x = np.select([side == 0, side == 1, side == 2], [along, np.full_like(s, half), -along], -half)
    z = np.select([side == 0, side == 1, side == 2], [np.full_like(s, -half), along, np.full_like(s, half)], -along)
    height = np.clip(EDGE_HEIGHT_CM, *config.height_cm)
    pos = np.stack([x, np.full_like(s, -height), z], -1)
    centre = np.array([0.0, -height, 0.0])   # stations level with each other: elevation 0 from here
    return dome_mod.from_positions(pos, (0.0, -LOOK_HEIGHT_CM, 0.0), config.K, config.resolution_px,
                                   center_cm=centre)


@dataclass
class Flight:
    """The drones' state: positions (N, 3) and velocities (N, 3), cm and cm/s."""
    positions: np.ndarray
    velocities: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.velocities is None:
            self.velocities = np.zeros_like(self.positions)


def fly(flight, goals, dt_s, config, obstacles_cm, around_cm=None):
    """One tick of flight towards `goals` (N, 3): round the sphere about `around_cm` (the target)
    rather than through it, at the speed that still stops at the goal within the acceleration limit,
    pushed away from drones and people nearer than their clearance and a stopping distance; the
    velocity change is clipped to the acceleration limit and the speed to the speed limit. Returns the
    distance each drone flew (cm). A point mass, written here: what the capture needs of a drone is
    where it can be a tick later, and a flight simulator would bring a physics engine for it."""
    p, v = flight.positions, flight.velocities
    if around_cm is not None:
        goals = _along_sphere(p, goals, np.asarray(around_cm), 2 * config.max_speed_cm_s * dt_s)
    to_goal = goals - p
    distance = np.linalg.norm(to_goal, axis=-1, keepdims=True)
    speed = np.minimum(config.max_speed_cm_s, _stopping_speed(distance, config.max_accel_cm_s2, dt_s))
    wanted = np.where(distance > 1e-6, to_goal / np.maximum(distance, 1e-6), 0.0) * speed
    # reach: the clearance plus what two drones closing at full speed need to stop
    stopping_cm = config.max_speed_cm_s ** 2 / config.max_accel_cm_s2
    wanted = wanted + _push(p, p, config.clearance_drones_cm + stopping_cm, 2 * config.max_speed_cm_s, same=True)
    if len(obstacles_cm):
        wanted = wanted + _push(p, obstacles_cm, config.clearance_people_cm + stopping_cm / 2,
                                2 * config.max_speed_cm_s)
    # never wanted below the lowest or above the highest height: brake for them as for a goal
    low, high = config.height_cm
    height = -p[:, 1]
    rise = np.clip(-wanted[:, 1], -_stopping_speed(height - low, config.max_accel_cm_s2, dt_s),
                   _stopping_speed(high - height, config.max_accel_cm_s2, dt_s))
    wanted[:, 1] = -rise
    # the acceleration goes to the height first (so that braking for a height limit always can),
    # what is left to the horizontal
    budget = config.max_accel_cm_s2 * dt_s
    change = wanted - v
    change[:, 1] = np.clip(change[:, 1], -budget, budget)
    left = np.sqrt(np.maximum(budget ** 2 - change[:, 1] ** 2, 0.0))[:, None]
    change[:, [0, 2]] = _clip_norm(change[:, [0, 2]], left)
    v = _clip_norm(v + change, config.max_speed_cm_s)
    new = p + v * dt_s
    new[:, 1] = -np.clip(-new[:, 1], low, high)   # braking keeps within them but for rounding
    travelled = np.linalg.norm(new - p, axis=-1)
    flight.positions, flight.velocities = new, (new - p) / dt_s
    return travelled


def _stopping_speed(distance_cm, accel, dt_s):
    """The fastest speed from which a drone, slowing by accel * dt_s a tick, stops within distance_cm
    (v dt + v^2 / 2a = d: the discrete-time braking curve, which sqrt(2 a d) overshoots)."""
    d = np.maximum(distance_cm, 0.0)
    return accel * (np.sqrt(dt_s ** 2 + 2 * d / accel) - dt_s)


def _along_sphere(p, goals, centre, step_cm):
    """The point `step_cm` ahead on the way from p to goals (N, 3) along the sphere round `centre`
    (radius and direction interpolated together), or the goal itself once within one step."""
    a, b = p - centre, goals - centre
    ra, rb = np.linalg.norm(a, axis=-1, keepdims=True), np.linalg.norm(b, axis=-1, keepdims=True)
    ua, ub = a / np.maximum(ra, 1e-6), b / np.maximum(rb, 1e-6)
    angle = np.arccos(np.clip((ua * ub).sum(-1, keepdims=True), -1.0, 1.0))
    arc = angle * np.maximum(ra, rb)
    f = np.clip(step_cm / np.maximum(arc, 1e-6), 0.0, 1.0)
    sin = np.sin(angle)
    safe = sin > 1e-6
    wa = np.where(safe, np.sin((1 - f) * angle) / np.where(safe, sin, 1.0), 1 - f)
    wb = np.where(safe, np.sin(f * angle) / np.where(safe, sin, 1.0), f)
    ahead = centre + (wa * ua + wb * ub) * (ra + f * (rb - ra))
    return np.where(arc <= step_cm, goals, ahead)


def _push(p, others, reach_cm, speed, same=False):
    """(N, 3) velocity away from each of `others` nearer than reach_cm, growing to `speed` at contact."""
    d = p[:, None] - others[None]                                   # (N, M, 3)
    dist = np.linalg.norm(d, axis=-1)
    if same:
        np.fill_diagonal(dist, np.inf)
    strength = np.clip(1 - dist / reach_cm, 0, None) * speed
    return (d / np.maximum(dist, 1e-6)[..., None] * strength[..., None]).sum(1)


def _clip_norm(x, limit):
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x * np.minimum(1.0, limit / np.maximum(n, 1e-9))


class DroneWorld(World):
    """The open-space world. `dome` is the anchor's viewpoints (the virtual dome round the origin for
    `target`); `centre_from` is where the virtual dome is centred each tick: `estimate` (what the
    cameras reconstructed of the target a tick before, as a real rig must) or `truth` (the target's
    true position a tick before: training's shortcut, so that every viewpoint's view of every tick
    can be computed beforehand)."""

    def __init__(self, people, config=DroneConfig(), seed=0, detector=None, cache=True, anchor="target",
                 centre_from="estimate", scene=None, n_drones=None):
        if anchor not in ANCHORS:
            raise InputError(f"drone anchor {anchor!r}: expected one of {', '.join(ANCHORS)}")
        config.check(n_drones or 2, people.count)
        dome = {"target": virtual_dome, "area": area_dome, "edges": edge_stations}[anchor](config)
        super().__init__(people, dome, seed, detector, cache, scene=scene)
        self.config, self.anchor, self.centre_from = config, anchor, centre_from
        self.target = config.target
        self.dt_s = 1.0 / people.fps
        self.home = np.array([0.0, -config.centre_height_cm, 0.0])   # the centre `dome` is placed round
        pelvis = people.joints_cm[:, self.target, INDEX["body_center"]]
        above = pelvis * np.array([1.0, 0.0, 1.0]) + self.home
        # the virtual dome's centre at each tick: over the target a tick before (the first tick: where
        # it stands, as a rig is launched round its subject)
        self.centres = np.concatenate([above[:1], above[:-1]])
        self.flight = None

    def anchored(self, anchor):
        """The same crowd and settings on another anchor's viewpoints."""
        return DroneWorld(self.people, self.config, self.seed, self.detector, self._cache is not None, anchor,
                          self.centre_from, self.scene)

    def with_seed(self, seed):
        other = DroneWorld(self.people, self.config, seed, self.detector, False, self.anchor, self.centre_from,
                           self.scene)
        other.centres = self.centres   # the same dome, wherever the estimate takes it
        return other

    # --- viewpoints as placed --------------------------------------------------------------------
    def offset(self, tick):
        """How far the anchor's viewpoints stand from where `dome` has them, at `tick` (cm)."""
        return self.centres[tick] - self.home if self.anchor == "target" else np.zeros(3)

    def goals(self, tick, viewpoints):
        """Where the drones at `viewpoints` must be at `tick`, inside the flight box and height limits."""
        pos = self.dome.positions[viewpoints] + self.offset(tick)
        bound = 50.0 * self.config.area_m + self.config.margin_cm
        pos[:, [0, 2]] = np.clip(pos[:, [0, 2]], -bound, bound)
        pos[:, 1] = -np.clip(-pos[:, 1], *self.config.height_cm)
        return pos

    def look_point(self, tick):
        """Where the cameras aim: the target's estimate, or the area's centre for a fixed rig."""
        return self.centres[tick] if self.anchor == "target" else np.array([0.0, -LOOK_HEIGHT_CM, 0.0])

    def rig(self, tick, viewpoints):
        return self._rig_at(self.goals(tick, viewpoints), tick, viewpoints)

    def _rig_at(self, positions, tick, viewpoints):
        R = dome_mod.look_at(positions, self.look_point(tick))
        t = -np.einsum("vij,vj->vi", R, positions)
        return Rig(self.dome.K[viewpoints], self.dome.dist[viewpoints], R, t, self.dome.resolution[viewpoints],
                   positions)

    def cameras(self, tick, viewpoints=None):
        vps = np.arange(self.dome.size) if viewpoints is None else viewpoints
        return self.rig(tick, vps).moving_cameras(self.dome.radius_cm)

    def observe(self, tick, viewpoints=None):
        if self.anchor == "target" and self.centre_from == "estimate" and self._cache is not None:
            self._cache.pop(tick - 2, None)  # the centres of past ticks no longer change; keep memory flat
        return super().observe(tick, viewpoints)

    # --- the committed drones --------------------------------------------------------------------
    def place(self, tick, viewpoints, previous, flight=None):
        """Fly the drones (this world's, or `flight`) one tick towards `viewpoints`; at the first,
        `previous` None, they are launched there. Returns their Rig and the distance each flew (cm)."""
        goals = self.goals(tick, np.asarray(viewpoints))
        if flight is None:
            self.flight = self.flight or Flight(goals.copy())
            flight = self.flight
        if previous is None:
            flight.positions, flight.velocities = goals.copy(), np.zeros_like(goals)
            travel = np.zeros(len(goals))
        else:
            travel = fly(flight, goals, self.dt_s, self.config, self._obstacles(tick),
                         self.look_point(tick) if self.anchor == "target" else None)
        return self._rig_at(flight.positions, tick, viewpoints), travel

    def shoot(self, tick, viewpoints, previous, flight=None):
        rig, travel = self.place(tick, viewpoints, previous, flight)
        obs = self._observe(tick, np.asarray(viewpoints), rig)
        return Shot(rig.moving_cameras(self.dome.radius_cm), obs, travel, self.collided(tick, rig.positions))

    def _obstacles(self, tick):
        joints, valid = self.truth(tick)
        return joints[valid]

    def collided(self, tick, positions):
        """(N,) drones at `positions` nearer to a person's joint or to another drone than their clearances."""
        near_drone = np.linalg.norm(positions[:, None] - positions[None], axis=-1) + np.eye(len(positions)) * 1e9
        hit = near_drone.min(1) < self.config.clearance_drones_cm
        people = self._obstacles(tick)
        if len(people):
            hit |= np.linalg.norm(positions[:, None] - people[None], axis=-1).min(1) < self.config.clearance_people_cm
        return hit

    def follow(self, tick, estimate_cm):
        """Centre the next tick's virtual dome under the target's estimated body centre (where there is
        one; else it stays)."""
        if self.anchor != "target" or self.centre_from != "estimate" or tick + 1 >= self.frames:
            return
        pelvis = estimate_cm[self.target, INDEX["body_center"]]
        if np.isfinite(pelvis).all():
            self.centres[tick + 1] = [pelvis[0], self.home[1], pelvis[2]]
        else:
            self.centres[tick + 1] = self.centres[tick]
