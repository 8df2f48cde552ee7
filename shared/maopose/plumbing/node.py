"""What the services share besides the bus: the scene flags (as `maopose eval` takes them) and the
world they describe, and the mapping from an endless tick count to the scene's frames."""

import numpy as np

from .. import dome as dome_mod
from .bus import service_parser
from ..fusion import TRIANGULATION_METHODS
from .settings import add_scene_flags, env
from ..world.detector import DetectorConfig
from ..world.video import calibration_for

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

    return EvalSettings(scene=args.scene, cameras=(args.cameras,), frames=args.frames, seeds=1, seed_base=args.seed,
                        fps=args.fps, people=args.people, dome=args.dome,
                        calibration=calibration_for(args.scene, args.calibration),
                        detector=DetectorConfig.from_overrides(args.detector))


def world_of(args, cache=False):
    """The same World `maopose eval` builds for this scene and seed (no cache by default: a service
    looks at a few viewpoints per tick)."""
    from ..evaluate import make_world

    return make_world(settings_of(args), args.seed, cache=cache)


def dome_of(args):
    return dome_mod.from_spec(args.dome, calibration_for(args.scene, args.calibration))


def scene_frame(tick, frames):
    """Scene frame shown at `tick`: the scene, then back and forth over it (no jump at the end)."""
    if frames <= 1:
        return 0
    period = 2 * (frames - 1)
    k = int(tick) % period
    return int(np.where(k < frames, k, period - k))
