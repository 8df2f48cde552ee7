"""Bus messages: msgpack maps with a schema version, validated on receipt.

Arrays travel as {"dtype", "shape", "data"} maps. Every message of a kind is checked against its
spec below: version, fields, dtypes, shapes (named dims must agree across a message's arrays) and
finiteness. A message that fails raises BadMessage, which services count and drop.
"""

import math
import os

import msgpack
import numpy as np

from ..skeleton import J

SCHEMA_VERSION = 1
ARRAY_TAG = "__nd__"


class BadMessage(ValueError):
    """A message that cannot be used: undecodable, wrong version, wrong field, shape or value."""


def _array(dtypes, shape, finite=True):
    return ("array", tuple(np.dtype(d) for d in dtypes), shape, finite)


INT, FLOAT, BOOL, STR, INTS, BYTES = "int", "float", "bool", "str", "ints", "bytes"
MAX_IMAGE_BYTES = 8 * 2**20   # a frame's image, encoded


def optional(spec):
    """A field a message may leave out (it then decodes as None): added to a kind after messages
    without it were recorded."""
    return ("optional", spec)


F64 = ("float64",)
HEADER = {"tick": INT, "capture_ns": INT}

# What each kind holds (besides "v" and "kind"). Named dims: P people, n detected people, C H W feature.
SPECS = {
    "frame": {**HEADER, "camera": INT, "viewpoint": INT, "seed": INT, "resolution_px": INTS, "stage_s": FLOAT,
              "uv_px": _array(F64, ("P", J, 2)), "depth_cm": _array(F64, ("P", J)),
              "in_view": _array(("bool",), ("P", J)), "seen": _array(("bool",), ("P", J)),
              "valid": _array(("bool",), ("P", J)),
              # how the camera sees each person (detector.view_geometry): the sim backbone's errors
              # depend on it; a real camera's frame carries none
              "elevation_deg": optional(_array(F64, ("P",))), "facing_cos": optional(_array(F64, ("P",))),
              # the rendered image (world/render.py) or a camera's: encoded as image_encoding says
              # ("jpeg"), image_size_px (w, h); a frame of the sim backbone alone carries none
              "image": optional(BYTES), "image_encoding": optional(STR), "image_size_px": optional(INTS),
              # where a moving camera (a drone) was: world -> camera [R | t], t in cm; without it the
              # camera stands at its viewpoint's calibration
              "camera_pose": optional(_array(F64, (3, 4)))},
    "truth": {**HEADER, "joints_cm": _array(F64, ("P", J, 3)), "valid": _array(("bool",), ("P", J)),
              "stage_s": FLOAT},
    # missing joints travel as confidence 0 at (0, 0): every number on the bus is finite
    "pose2d": {**HEADER, "camera": INT, "viewpoint": INT, "people": _array(F64, ("n", J, 3)),
               "ids": _array(("int32", "int64"), ("n",)), "id_space": INT, "stage_s": FLOAT,
               "camera_pose": optional(_array(F64, (3, 4)))},   # the frame's, passed on
    "feature": {**HEADER, "camera": INT, "viewpoint": INT, "feature": _array(("float16",), ("C", "H", "W")),
                "n_people": INT, "stage_s": FLOAT},
    # agents: every agent ready with `agent` (a process's, their features encoded together)
    "ready": {**HEADER, "agent": INT, "viewpoint": INT, "stage_s": FLOAT, "agents": optional(INTS)},
    # through: the last agent the query asks for; the process of the asked agent answers for those
    # of its agents up to it in turn, each reply on its agent's key (None: the asked agent alone)
    # people: the tick's fused people as pose3d carries them, for agents of the fused state (C3)
    "plan_request": {"tick": INT, "earlier": INTS, "deadline_ns": INT, "through": optional(INT),
                     "people": optional(_array(F64, ("m", J, 4)))},
    # agent i's answer and the plans before it, told to agent i + 1 in another process: a hint to
    # plan ahead, used only if the coordinator's query then carries the same plans
    "planned": {"tick": INT, "earlier": INTS},
    "plan_reply": {"tick": INT, "capture_ns": INT, "agent": INT, "viewpoint": INT, "azimuth": FLOAT,
                   "elevation": FLOAT, "logp": FLOAT, "compute_s": FLOAT, "encode_s": FLOAT,
                   "waited_s": FLOAT},
    "commit": {**HEADER, "targets": INTS, "fallbacks": INTS, "next_capture_ns": INT, "commit_ns": INT,
               "consensus_s": FLOAT, "plan_s": _array(F64, ("N",)), "encode_s": _array(F64, ("N",)),
               "deadline_missed": BOOL, "last": BOOL},
    # pose3d's fourth column: 1 triangulated this tick, 0.5 carried from an earlier tick, 0 never seen
    "pose3d": {**HEADER, "people": _array(F64, ("m", J, 4)), "ids": _array(("int32", "int64"), ("m",)),
               "views": INTS, "backbone_s": _array(F64, ("V",)), "stage_s": FLOAT, "published_ns": INT},
    "quality": {"tick": INT, "visibility": _array(F64, ("P",)), "reward_q": FLOAT},
    # the world's answer to a coordinator that starts: the last tick it captured (-1: none yet) and
    # where the cameras were for it; the request is a bare "state_request"
    "state_request": {},
    "world_state": {"tick": INT, "targets": INTS},
    # target_mpjpe_mm: the followed person's, in the drones' world
    "eval": {"tick": INT, "mpjpe_mm": FLOAT, "viewpoints": INTS, "target_mpjpe_mm": optional(FLOAT)},
    # the drones' world: where each drone was at a tick's capture, how far it flew to get there,
    # and which came nearer to a person or another drone than their clearance
    "drones": {**HEADER, "positions_cm": _array(F64, ("N", 3)), "travel_cm": _array(F64, ("N",)),
               "collided": _array(("bool",), ("N",)), "target": INT, "centre_cm": _array(F64, (3,))},
}


def _pack_value(value):
    if isinstance(value, np.ndarray):
        return {ARRAY_TAG: True, "dtype": value.dtype.str, "shape": list(value.shape),
                "data": np.ascontiguousarray(value).tobytes()}
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, tuple):  # msgpack writes a tuple as the list a receiver reads
        return list(value)
    return value


# Where MAOPOSE_CHECK_SENT is set (the tests set it, and the services they start inherit it), a
# sender checks each message as its receivers will, so that a bug fails where the message is made.
# Off by default: every receiver checks every message it reads, drops and counts a bad one, and the
# second check cost a tick about 1 ms of CPU over the services (docs/BENCHMARKS.md).
CHECK_SENT = os.environ.get("MAOPOSE_CHECK_SENT", "") == "1"


def encode(kind, **fields):
    """bytes of a `kind` message; with CHECK_SENT, the fields checked as a receiver would check them
    (on the map msgpack is given: it reads back the same)."""
    message = {"v": SCHEMA_VERSION, "kind": kind, **{k: _pack_value(v) for k, v in fields.items()}}
    if CHECK_SENT:
        validate(kind, message)
    return msgpack.packb(message, use_bin_type=True)


def decode(kind, payload):
    """The fields of a `kind` message (arrays as numpy), or BadMessage saying what is wrong."""
    return validate(kind, _unpack(payload))


# msgpack reads with explicit limits (unpackb takes no buffer size: the payload's is checked first):
# no message of ours comes near them, and garbage that claims more is refused before it is allocated
MAX_PAYLOAD_BYTES = 16 * 2**20
UNPACK_LIMITS = dict(max_bin_len=MAX_IMAGE_BYTES, max_str_len=2**16, max_array_len=2**16, max_map_len=256,
                     max_ext_len=0)


def _unpack(payload):
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise BadMessage(f"{len(payload)} bytes, expected at most {MAX_PAYLOAD_BYTES}")
    try:
        message = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True, **UNPACK_LIMITS)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise BadMessage(f"undecodable msgpack ({type(exc).__name__})") from None
    if not isinstance(message, dict):
        raise BadMessage(f"expected a msgpack map, got {type(message).__name__}")
    return message


def validate(kind, message):
    if message.get("v") != SCHEMA_VERSION:
        raise BadMessage(f"schema version {repr(message.get('v'))[:40]}, expected {SCHEMA_VERSION}")
    if message.get("kind") != kind:
        raise BadMessage(f"message kind {repr(message.get('kind'))[:40]}, expected {kind!r}")
    dims, out = {}, {}
    for name, spec in SPECS[kind].items():
        if isinstance(spec, tuple) and spec[0] == "optional":
            out[name] = None if message.get(name) is None else _check(kind, name, spec[1], message[name], dims)
            continue
        if name not in message:
            raise BadMessage(f"{kind}: missing field {name!r}")
        out[name] = _check(kind, name, spec, message[name], dims)
    if kind == "pose2d" and out["ids"].size and not (((out["ids"] >= 0) & (out["ids"] < out["id_space"])).all() or
                                                     (out["id_space"] == 0 and (out["ids"] == -1).all())):
        raise BadMessage(f"pose2d.ids: expected identities 0 to id_space - 1 ({out['id_space'] - 1}), "
                         "or all -1 with id_space 0")
    return out


_DTYPES = {np.dtype(d).str: np.dtype(d) for d in ("float64", "float16", "bool", "int32", "int64")}


def _check(kind, name, spec, value, dims):
    # the common case first and no string made unless it fails: every message on the bus passes here
    if isinstance(spec, tuple):
        return _check_array(kind, name, spec, value, dims)
    if spec == INT:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadMessage(f"{kind}.{name}: expected an integer, got {type(value).__name__}")
        return value
    if spec == FLOAT:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadMessage(f"{kind}.{name}: expected a finite number, got {value!r:.40}")
        return float(value)
    if spec == BOOL:
        if not isinstance(value, bool):
            raise BadMessage(f"{kind}.{name}: expected a boolean, got {type(value).__name__}")
        return value
    if spec == STR:
        if not isinstance(value, str) or len(value) > 64:
            raise BadMessage(f"{kind}.{name}: expected a short string")
        return value
    if spec == BYTES:
        if not isinstance(value, bytes) or len(value) > MAX_IMAGE_BYTES:
            raise BadMessage(f"{kind}.{name}: expected bytes, at most {MAX_IMAGE_BYTES}")
        return value
    if spec == INTS:
        if not isinstance(value, list) or not all(type(x) is int for x in value):
            raise BadMessage(f"{kind}.{name}: expected a list of integers")
        return value
    raise ValueError(f"{kind}.{name}: unknown spec {spec!r}")


def _check_array(kind, name, spec, value, dims):
    _, dtypes, shape, finite = spec
    if not isinstance(value, dict) or not value.get(ARRAY_TAG):
        raise BadMessage(f"{kind}.{name}: expected an array")
    try:
        dtype = _DTYPES.get(value["dtype"]) or np.dtype(value["dtype"])
        got = tuple(int(s) for s in value["shape"])
        array = np.frombuffer(value["data"], dtype=dtype).reshape(got)
    except Exception as exc:
        raise BadMessage(f"{kind}.{name}: unreadable array ({exc})") from None
    if dtype not in dtypes:
        raise BadMessage(f"{kind}.{name}: dtype {dtype}, expected {' or '.join(map(str, dtypes))}")
    if len(got) != len(shape):
        raise BadMessage(f"{kind}.{name}: shape {list(got)}, expected {len(shape)} dimensions {list(shape)}")
    for size, want in zip(got, shape):
        if isinstance(want, str):
            if dims.setdefault(want, size) != size:
                raise BadMessage(f"{kind}.{name}: dimension {want}={size} disagrees with {want}={dims[want]}")
        elif size != want:
            raise BadMessage(f"{kind}.{name}: shape {list(got)}, expected {list(shape)}")
    if finite and dtype.kind == "f" and not np.isfinite(array).all():
        raise BadMessage(f"{kind}.{name}: non-finite values")
    return array


def joints_to_wire(points):
    """(..., J, k) with NaN for missing joints -> finite, missing as zeros (confidence 0)."""
    return np.where(np.isfinite(points).all(-1, keepdims=True), points, 0.0)


def joints_from_wire(points):
    """Inverse of joints_to_wire: a joint of confidence 0 is missing (NaN position)."""
    points = np.array(points, dtype=float)
    points[points[..., -1] <= 0, :-1] = np.nan
    return points
