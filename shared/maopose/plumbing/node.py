"""What the services share besides the bus: the scene flags (as `maopose eval` takes them) and the
world they describe, the mapping from an endless tick count to the scene's frames, and the clock a
frame source (the world, a real camera) captures by."""

import queue

import numpy as np

from .. import dome as dome_mod
from ..fusion import TRIANGULATION_METHODS
from ..world.detector import DetectorConfig
from ..world.video import calibration_for
from .bus import now_ns, service_parser
from .settings import add_scene_flags, env

DEFAULT_SCENE_FRAMES = 200


def add_scene_args(parser):
    g = add_scene_flags(parser.add_argument_group("scene"))
    g.add_argument("--frames", type=int, default=env("FRAMES", DEFAULT_SCENE_FRAMES, int),
                   help="frames of the scene (ticks past the end play it backwards and forwards again)")
    g.add_argument("--seed", type=int, default=env("SEED", 0, int), help="the scene `maopose eval --seed-base N` runs")
    g.add_argument("--cameras", type=int, default=env("CAMERAS", 5, int), help="number of moving cameras")
    return parser


def add_fusion_args(parser):
    """How fusion triangulates: the fusion service runs with it, the recorder writes it down so that
    a replay fuses the same way."""
    parser.add_argument("--triangulation", choices=TRIANGULATION_METHODS, default=env("TRIANGULATION", "dlt"))
    return parser


def parser(description):
    return add_scene_args(service_parser(description))


def settings_of(args):
    # here, not at the top: the evaluation pulls in fusion and scipy.optimize (0.7 s), which a
    # backbone process, that never builds a world, would import at every start
    from ..evaluate import EvalSettings

    from ..world.drones import DroneConfig

    return EvalSettings(scene=args.scene, cameras=(args.cameras,), frames=args.frames, seeds=1, seed_base=args.seed,
                        fps=args.fps, people=args.people, dome=args.dome,
                        calibration=calibration_for(args.scene, args.calibration),
                        detector=DetectorConfig.from_overrides(args.detector), world=args.world,
                        drones=DroneConfig.from_overrides(args.drones))


def world_of(args, cache=False):
    """The same World `maopose eval` builds for this scene and seed (no cache by default: a service
    looks at a few viewpoints per tick)."""
    from ..evaluate import make_world

    return make_world(settings_of(args), args.seed, cache=cache)


def dome_of(args):
    """The viewpoints the agents choose among: the dome's, or the drones' virtual dome."""
    if getattr(args, "world", "dome") == "drones":
        from ..world.drones import DroneConfig, virtual_dome

        return virtual_dome(DroneConfig.from_overrides(args.drones))
    return dome_mod.from_spec(args.dome, calibration_for(args.scene, args.calibration))


def scene_frame(tick, frames):
    """Scene frame shown at `tick`: the scene, then back and forth over it (no jump at the end)."""
    if frames <= 1:
        return 0
    period = 2 * (frames - 1)
    k = int(tick) % period
    return int(np.where(k < frames, k, period - k))


class CommitClock:
    """The ticks a frame source captures: each commit's next tick, once, at the clock slot the
    commit names. Subscribed when made, so make it before the source announces itself: a commit
    sent as the coordinator sees the source appear is not missed."""

    def __init__(self, bus):
        self._commits = queue.Queue()
        bus.subscribe(bus.keys.commit, "commit", lambda key, commit: self._commits.put(commit))
        self.captured = -1   # the last tick captured

    def commits(self, stop):
        """(tick, commit) of every tick to capture, as soon as its commit is in (the slot may be
        ahead: `wait_for_slot`); ends on a stop."""
        while not stop.is_set():
            try:
                commit = self._commits.get(timeout=0.1)
            except queue.Empty:
                continue
            tick = commit["tick"] + 1
            if commit["last"] or tick <= self.captured:  # the end, or a commit repeated for a tick already taken
                continue
            yield tick, commit
            self.captured = tick

    @staticmethod
    def wait_for_slot(commit, stop):
        """Sleep until the slot `commit` names; True if stopped meanwhile."""
        wait_s = (commit["next_capture_ns"] - now_ns()) / 1e9
        return wait_s > 0 and stop.wait(wait_s)

    def ticks(self, stop):
        """(tick, commit) of every tick due, once its slot has come; ends on a stop."""
        for tick, commit in self.commits(stop):
            if self.wait_for_slot(commit, stop):
                return
            yield tick, commit
