"""People over time: real Panoptic `hdPose3d_stage1_coco19` frames and body sizes measured from them."""

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..dome import DATA_DIR
from ..errors import InputError
from ..skeleton import J

PANOPTIC_FPS = 29.97
END_EFFECTORS = ("l_ankle", "r_ankle", "l_wrist", "r_wrist")   # the feet and hands that touch things
DEFAULT_POSES = DATA_DIR / "panoptic" / "160906_band1" / "hdPose3d_stage1_coco19"


@dataclass
class People:
    joints_cm: np.ndarray   # (T, P, J, 3) world positions, cm
    valid: np.ndarray       # (T, P, J) joint annotated / person present
    ids: np.ndarray         # (P,) person ids
    fps: float
    contacts: np.ndarray = None   # (T, P, 4) END_EFFECTORS on the floor (procedural scenes' truth)
    chairs: object = None         # world.chairs.Boxes, one per person, where the people sit

    @property
    def frames(self):
        return self.joints_cm.shape[0]

    @property
    def count(self):
        return self.joints_cm.shape[1]


def load_panoptic_poses(directory, fps=10.0, min_confidence=0.1, frames=None):
    """Read a `hdPose3d_stage1_coco19` directory, down-sampled from 29.97 fps to `fps`.

    Joints whose confidence is below `min_confidence` (Panoptic writes -1 for missing) are invalid.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: pose directory not found (expected hdPose3d_stage1_coco19/)")
    files = sorted(directory.glob("body3DScene_*.json"))
    if not files:
        raise InputError(f"{directory}: no body3DScene_*.json files")
    step = PANOPTIC_FPS / fps
    picked = [files[int(round(k * step))] for k in range(int((len(files) - 1) / step) + 1)]
    if frames is not None:
        picked = picked[:frames]
    bodies = [_read_frame(f) for f in picked]
    ids = np.array(sorted({i for frame in bodies for i in frame}), dtype=int)
    index = {i: k for k, i in enumerate(ids)}
    joints = np.zeros((len(bodies), len(ids), J, 3))
    valid = np.zeros((len(bodies), len(ids), J), dtype=bool)
    for t, frame in enumerate(bodies):
        for pid, arr in frame.items():
            joints[t, index[pid]] = arr[:, :3]
            valid[t, index[pid]] = arr[:, 3] >= min_confidence
    return People(joints, valid, ids, fps)


def _read_frame(path):
    try:
        doc = json.loads(path.read_text())
        bodies = doc["bodies"]
        out = {}
        for b in bodies:
            arr = np.asarray(b["joints19"], dtype=float).reshape(J, 4)
            out[int(b["id"])] = np.where(np.isfinite(arr), arr, [0, 0, 0, -1])
        return out
    except FileNotFoundError:
        raise InputError(f"{path}: pose file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: expected 'bodies' with 'id' and 'joints19' (19 x 4 numbers)") from None


@lru_cache(maxsize=1)
def body_sizes_cm():
    """Median bone lengths (cm) of the real people in data/, the template for procedural bodies."""
    people = load_panoptic_poses(DEFAULT_POSES, fps=PANOPTIC_FPS)
    x, ok = people.joints_cm, people.valid

    def length(a, b):
        d = np.linalg.norm(x[..., a, :] - x[..., b, :], axis=-1)[ok[..., a] & ok[..., b]]
        return float(np.median(d))

    return {
        "torso": length(0, 2), "head": length(0, 1),
        "shoulder_half": 0.5 * length(3, 9), "hip_half": 0.5 * length(6, 12),
        "upper_arm": 0.5 * (length(3, 4) + length(9, 10)), "forearm": 0.5 * (length(4, 5) + length(10, 11)),
        "thigh": 0.5 * (length(6, 7) + length(12, 13)), "shin": 0.5 * (length(7, 8) + length(13, 14)),
    }
