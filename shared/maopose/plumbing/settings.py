"""Settings from MAOPOSE_* environment variables: the defaults of the flags of every service and of
`maopose up`, read without loading the bus."""

import os

from ..errors import InputError

# the tick's defaults: `maopose up`'s, and the coordinator's and fusion's when they run alone
DEFAULT_RATE_HZ = 10.0
DEFAULT_READY_DEADLINE_MS = 60.0
DEFAULT_PLAN_DEADLINE_MS = 10.0
DEFAULT_FUSION_DEADLINE_MS = 80.0


def id_list(text):
    """'0,1,2' -> [0, 1, 2]: the cameras or agents one process serves."""
    return [int(a) for a in text.split(",") if a.strip()]


_EXPECTED = {int: "an integer", float: "a number", id_list: "integers separated by commas, e.g. 0,1,2"}


def env(name, default=None, convert=None):
    """MAOPOSE_<name>, or `default` where it is unset; `convert` (int, float, id_list) reads the text,
    and text it cannot read is refused in one line that names the variable."""
    text = os.environ.get(f"MAOPOSE_{name}")
    if text is None:
        return default
    if convert is None:
        return text
    try:
        return convert(text)
    except ValueError:
        raise InputError(f"MAOPOSE_{name}={text!r}: expected {_EXPECTED[convert]}") from None


def add_scene_flags(parser):
    """The scene flags every command and service takes (`maopose eval`, `up`, the services), each
    defaulting to its MAOPOSE_* variable: defined here once."""
    from ..world.scenes import SCENE_HELP

    parser.add_argument("--scene", default=env("SCENE", "mafia"), help=f"{SCENE_HELP} (env MAOPOSE_SCENE)")
    parser.add_argument("--people", type=int, default=env("PEOPLE", 0, int) or None,
                        help="override the scene's number of people (env MAOPOSE_PEOPLE)")
    parser.add_argument("--fps", type=float, default=env("FPS", 10.0, float),
                        help="control rate the scene is sampled at (env MAOPOSE_FPS)")
    parser.add_argument("--dome", default=env("DOME", "hd"),
                        help="hd | vga (from --calibration) | WxH synthetic sphere (env MAOPOSE_DOME)")
    parser.add_argument("--calibration", default=env("CALIBRATION"),
                        help="Panoptic calibration_<seq>.json (default: shipped 160906_band1; env MAOPOSE_CALIBRATION)")
    parser.add_argument("--world", choices=("dome", "drones"), default=env("WORLD", "dome"),
                        help="dome: the studio; drones: open space, drones on a virtual dome over a target (scene "
                             "street; policies fixed = a rig round the area's edge, fixed-dome, follow, and the "
                             "dome's) (env MAOPOSE_WORLD)")
    parser.add_argument("--drones", default=env("DRONES", ""), metavar="KEY=VALUE,...",
                        help="the drones' world: area_m, target, fov_deg, resolution_px=WxH, radius_cm, "
                             "elevation_deg=A:B, height_cm=A:B, max_speed_cm_s, max_accel_cm_s2, clearance_people_cm, "
                             "clearance_drones_cm, ... (env MAOPOSE_DRONES)")
    return add_detector_flag(parser)


def add_detector_flag(parser):
    """--detector, the sim backbone's changes to the detector model (a backbone service takes it alone)."""
    from ..world.detector import DETECTOR_HELP

    parser.add_argument("--detector", default=env("DETECTOR", ""), metavar="KEY=VALUE,...",
                        help=f"{DETECTOR_HELP} (env MAOPOSE_DETECTOR)")
    return parser
