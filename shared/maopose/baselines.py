"""The paper's non-learned baselines, and a fixed rig.

Every planner chooses the viewpoints of the cameras for the coming frame. Baselines that pick a new
set each frame match camera identities to the previous frame with the Hungarian algorithm on
geodesic distance (as the paper does), which lowers how far cameras move without changing the set.
"""

import importlib

import numpy as np

from .errors import InputError
from .fusion.triangulation import Cameras, _weights, normal_matrices, solve_views, undistort
from .metrics import joint_errors_mm
from .world.simulation import World

GREEDY_MAX_PAIRS = 2000  # first step of Greedy on big domes: this many candidate pairs, sampled


def match_identities(dome, previous, chosen):
    """Reorder `chosen` so that camera i takes the chosen viewpoint nearest (jointly) to previous[i]."""
    if previous is None:
        return np.asarray(chosen)
    from scipy.optimize import linear_sum_assignment  # here: scipy.optimize took 0.3 s of every agent's start

    cost = dome.pairwise_geodesic_cm()[np.ix_(previous, chosen)]
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(previous), dtype=int)
    out[rows] = np.asarray(chosen)[cols]
    return out


def snap_distinct(dome, azimuth, elevation):
    """Snap each direction to the nearest viewpoint not taken by an earlier one."""
    free = np.ones(dome.size, bool)
    out = []
    for az, el in zip(azimuth, elevation):  # N cameras: a handful of steps, each vectorised over the dome
        v = int(dome.snap(az, el, free))
        free[v] = False
        out.append(v)
    return np.array(out)


class Planner:
    name = "planner"
    anchor = "target"  # the drones' world: which viewpoints it plans on (world/drones.py ANCHORS)
    uses_truth = False
    plans_in_agents = False  # True: the stack runs it as one agent service per camera, else in the coordinator

    def reset(self, world, n_cameras, rng):
        self.world, self.dome, self.n, self.rng = world, world.dome, n_cameras, rng
        if not self.plans_in_agents:  # match_identities every tick: its scipy loaded now, not in tick 1 (0.3 s)
            importlib.import_module("scipy.optimize")

    def select(self, tick, previous, reconstructor):
        raise NotImplementedError


class RandomPlanner(Planner):
    name = "random"

    def select(self, tick, previous, reconstructor):
        return match_identities(self.dome, previous, self.rng.choice(self.dome.size, self.n, replace=False))


class AngleSpreadPlanner(Planner):
    """Azimuths 2 pi / N apart from a random start, each at a random elevation."""
    name = "anglespread"

    def select(self, tick, previous, reconstructor):
        az = self.rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(self.n) / self.n
        el = self.rng.uniform(*self.dome.elevation_range, self.n)
        return match_identities(self.dome, previous, snap_distinct(self.dome, az, el))


class FixedPlanner(Planner):
    """A static rig a user would install: azimuths evenly spread, elevations alternating between the
    lower and upper third of the dome; it never moves. `viewpoints`: the user's own rig instead
    (`--policy fixed=2,4,6,13,19`)."""
    name = "fixed"

    def __init__(self, viewpoints=None):
        self.viewpoints = None if viewpoints is None else np.asarray(viewpoints, int)

    def check(self, dome, n_cameras):
        if self.viewpoints is None:
            return
        v = self.viewpoints
        if len(v) != n_cameras or len(set(v.tolist())) != len(v) or v.min() < 0 or v.max() >= dome.size:
            raise InputError(f"--policy fixed={','.join(map(str, v))}: expected {n_cameras} distinct viewpoints "
                             f"of 0-{dome.size - 1}, one per camera")

    def reset(self, world, n_cameras, rng):
        super().reset(world, n_cameras, rng)
        if self.viewpoints is not None:
            self.check(self.dome, n_cameras)
            self.rig = self.viewpoints.copy()
            return
        self.rig = formation(self.dome, n_cameras)

    def select(self, tick, previous, reconstructor):
        return self.rig


class GreedyPlanner(Planner):
    """Oracle: reads the truth. Takes the pair of views with the lowest true error, then adds the view
    that lowers the true error most until N are chosen. Error is that of the reconstruction the
    pipeline would make: triangulated joints, joints from earlier frames, 500 mm where none."""
    name = "greedy"
    uses_truth = True

    def select(self, tick, previous, reconstructor):
        self.cams = self.world.cameras(tick)  # where every viewpoint is this tick (the drones' dome moves)
        truth, valid = self.world.truth(tick)
        xy, w = zip(*(self._views(world, tick, reconstructor) for world in self._draws()))
        chosen = greedy_views(self.cams, np.stack(xy), np.stack(w), truth, valid, reconstructor.memory, self.n,
                              reconstructor.config.outlier_px, self.rng)
        return match_identities(self.dome, previous, chosen)

    def _draws(self):
        """The worlds whose detections Greedy weighs: this frame's own."""
        return [self.world]

    def _views(self, world, tick, reconstructor):
        """Undistorted positions (V, P*J, 2) and weights (V, P*J) of what every viewpoint detects."""
        detections = world.observe(tick).detections
        V, P, J = detections.shape[:3]
        points = detections.reshape(V, P * J, 3)
        w, _ = _weights(points, reconstructor.config.min_confidence)
        return undistort(points[..., :2], self.cams.K, self.cams.dist), w


class ExpectedGreedyPlanner(GreedyPlanner):
    """Greedy blind to this frame's detector noise: it reads the true poses, but weighs each set of
    views by its mean true error over `draws` detections drawn for other seeds of the same world.
    Greedy also reads where the detector happened to err this frame, which no camera can know
    beforehand (the simulated errors are drawn afresh every tick); this is the bound for a policy
    that knows everything else. More draws make the bound tighter and slower."""
    name = "greedy-expected"

    def __init__(self, draws=16):
        self.draws = draws

    def reset(self, world, n_cameras, rng):
        super().reset(world, n_cameras, rng)
        self.others = [world.with_seed(int(seed))
                       for seed in np.random.SeedSequence([world.seed, 7]).generate_state(self.draws)]

    def _draws(self):
        return self.others


def set_errors(cams, xy, w, normals, truth, valid, memory, sets, outlier_px):
    """The mean true error (mm) of each set of views (S, n) of one frame, averaged over the D draws
    of its detections: xy (D, V, P*J, 2), w (D, V, P*J) and their normal matrices; the pipeline's
    memory (P, J, 3) fills what a set does not triangulate (500 mm where nothing does)."""
    P, J = truth.shape[:2]
    total = 0.0
    for x, wd, normal in zip(xy, w, normals):  # a handful of draws, each vectorised over the sets
        Xn, _ = solve_views(cams.P[sets], x[sets], wd[sets], cams.focal_px[sets], outlier_px=outlier_px,
                            normal=normal[sets])
        X = (Xn * cams.scale_cm + cams.center_cm).reshape(len(sets), P, J, 3)
        X = np.where(np.isfinite(X), X, memory)
        total = total + np.nanmean(joint_errors_mm(X, truth, valid).reshape(len(sets), -1), axis=1)
    return total / len(xy)


def greedy_views(cams, xy, w, truth, valid, memory, n, outlier_px, rng):
    """Greedy's choice of n views of one frame: cams for every viewpoint, xy (D, V, P*J, 2) undistorted
    and w (D, V, P*J) weights of what each sees in each of D draws of the detections (a set's error
    is its mean over the draws; D = 1: the frame's own), truth/valid/memory (P, J, ...) as the
    pipeline has them (memory None: nothing reconstructed yet)."""
    V = xy.shape[1]
    P, J = truth.shape[:2]
    memory = np.full((P, J, 3), np.nan) if memory is None else memory
    normals = [normal_matrices(cams.P, x, wd) for x, wd in zip(xy, w)]  # each view's share, summed per set

    def errors(sets):
        return set_errors(cams, xy, w, normals, truth, valid, memory, sets, outlier_px)

    i, j = np.triu_indices(V, 1)
    if len(i) > GREEDY_MAX_PAIRS:
        pick = rng.choice(len(i), GREEDY_MAX_PAIRS, replace=False)
        i, j = i[pick], j[pick]
    pairs = np.stack([i, j], 1)
    chosen = list(pairs[np.argmin(errors(pairs))])
    while len(chosen) < n:
        rest = np.setdiff1d(np.arange(V), chosen)
        sets = np.concatenate([np.tile(chosen, (len(rest), 1)), rest[:, None]], 1)
        chosen.append(int(rest[np.argmin(errors(sets))]))
    return np.array(chosen)


class LaggedGreedyPlanner(ExpectedGreedyPlanner):
    """The frame-late oracle: Greedy's search on the last frame's truth, each set scored on detector
    draws of other seeds of the same world, never this frame's. What a planner could do that knew
    where everyone was a frame ago and nothing of the detector's luck: Greedy's lead over it is
    reading this frame's detections, which no camera can know before it moves."""
    name = "greedy-lagged"

    def __init__(self, draws=4):
        super().__init__(draws)

    def select(self, tick, previous, reconstructor):
        return super().select(max(tick - 1, 0), previous, reconstructor)


SEARCH_SEEDS = range(1000, 1004)   # the training seeds: a rig searched on them never sees the evaluated ones
SEARCH_FRAMES = 120
SEARCH_EVERY = 6                   # frames apart in the search (every 0.6 s at 10 fps)
SEARCH_STARTS = 4
_best_rigs = {}                    # (scene, people, cameras, dome, detector) -> rig: searched once a process


class BestStaticPlanner(Planner):
    """The best static rig a search finds for the scene: coordinate descent over the viewpoints (one
    camera moved at a time to the viewpoint that lowers the mean true error most, until none does)
    from the usual rig and random ones, on the scene's training seeds (never the evaluated seeds);
    it then never moves. The bound of what placing cameras once, well, is worth."""
    name = "best-static"

    def reset(self, world, n_cameras, rng):
        super().reset(world, n_cameras, rng)
        if world.scene is None:
            raise InputError("--policy best-static: the world has no scene name to search other seeds of")
        key = (world.scene, world.people.count, n_cameras, world.dome.size, world.detector)
        if key not in _best_rigs:
            _best_rigs[key] = best_static_rig(world, n_cameras)
        self.rig = _best_rigs[key]

    def select(self, tick, previous, reconstructor):
        return self.rig


def best_static_rig(world, n_cameras, seeds=None, frames=None, every=None):
    """The rig (n_cameras viewpoints) of least mean true error over frames of the scene at `seeds`
    (default SEARCH_SEEDS, SEARCH_FRAMES, SEARCH_EVERY)."""
    seeds, frames, every = seeds or SEARCH_SEEDS, frames or SEARCH_FRAMES, every or SEARCH_EVERY
    from .fusion.reconstruct import FusionConfig
    from .world.scenes import make_people

    dome = world.dome
    cams = Cameras.from_dome(dome, np.arange(dome.size))
    outlier_px = FusionConfig().outlier_px
    views = []   # per frame: (xy, w, normals, truth, valid) for every viewpoint
    for seed in seeds:
        other = World(make_people(world.scene, frames, world.people.fps, world.people.count, seed), dome, seed,
                      world.detector, cache=False)
        for t in range(0, frames, every):
            points = other.observe(t).detections.reshape(dome.size, -1, 3)
            w, _ = _weights(points, FusionConfig().min_confidence)
            xy = undistort(points[..., :2], cams.K, cams.dist)
            views.append((xy[None], w[None], [normal_matrices(cams.P, xy, w)], *other.truth(t)))

    def errors(sets):
        return sum(set_errors(cams, xy, w, normals, truth, valid, np.full(truth.shape, np.nan), sets, outlier_px)
                   for xy, w, normals, truth, valid in views) / len(views)

    rng = np.random.default_rng(0)
    fixed = FixedPlanner()
    fixed.reset(world, n_cameras, rng)
    starts = [fixed.rig] + [rng.choice(dome.size, n_cameras, replace=False) for _ in range(SEARCH_STARTS - 1)]
    best, best_error = None, np.inf
    for rig in starts:
        rig, error = np.array(rig), errors(np.array([rig]))[0]
        improved = True
        while improved:
            improved = False
            for i in range(n_cameras):
                rest = np.setdiff1d(np.arange(dome.size), rig)
                sets = np.tile(rig, (len(rest), 1))
                sets[:, i] = rest
                e = errors(sets)
                if e.min() < error - 1e-6:
                    rig, error, improved = sets[np.argmin(e)], float(e.min()), True
        if error < best_error:
            best, best_error = rig, error
    return np.sort(best)


class FollowPlanner(FixedPlanner):
    """The drones' follow controller: the cameras keep one formation round the target's estimate
    (the fixed rig's viewpoints on the virtual dome that moves with it)."""
    name = "follow"


def formation(dome, n_cameras, azimuth=0.0):
    """The follow controller's formation (the fixed rig's viewpoints), turned by `azimuth` (rad):
    where a rig of drones is launched round its target."""
    lo, hi = dome.elevation_range
    az = azimuth + 2 * np.pi * np.arange(n_cameras) / n_cameras
    el = np.where(np.arange(n_cameras) % 2 == 0, lo + (hi - lo) / 3, lo + 2 * (hi - lo) / 3)
    return snap_distinct(dome, az, el)


class EdgeRigPlanner(FixedPlanner):
    """The drones' fixed rig: cameras on stations round the area's edge, evenly spread, never moving."""
    name = "fixed"
    anchor = "edges"


class AreaDomePlanner(FixedPlanner):
    """A fixed dome over the area's centre: the studio's fixed rig, as large as the area."""
    name = "fixed-dome"
    anchor = "area"


BASELINES = {p.name: p for p in (RandomPlanner, AngleSpreadPlanner, GreedyPlanner, ExpectedGreedyPlanner,
                                   LaggedGreedyPlanner, FixedPlanner, BestStaticPlanner)}
DRONE_BASELINES = {p.name: p for p in (RandomPlanner, AngleSpreadPlanner, GreedyPlanner, ExpectedGreedyPlanner,
                                         LaggedGreedyPlanner, EdgeRigPlanner, AreaDomePlanner, FollowPlanner)}


def make_baseline(name, world="dome"):
    known = DRONE_BASELINES if world == "drones" else BASELINES
    if name not in known:
        raise InputError(f"--policy {name!r}: expected one of {', '.join(known)}, fixed=V,V,..., "
                         "maopose=PATH or actor=PATH" + (" (in the drones' world)" if world == "drones" else ""))
    return known[name]()


def fixed_rig(spec):
    """`fixed=2,4,6,13,19`: a FixedPlanner on those viewpoints."""
    text = spec.split("=", 1)[1]
    try:
        return FixedPlanner([int(v) for v in text.split(",")])
    except ValueError:
        raise InputError(f"--policy {spec!r}: expected viewpoint numbers, e.g. fixed=2,4,6,13,19") from None
