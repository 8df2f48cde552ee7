"""Policy checkpoints: the weights plus what they were trained on, checked when loaded.

A checkpoint is a file of torch.save. `read` opens it without torch, as numpy arrays: the agent
and coordinator processes, and `maopose up` itself, run the numpy CameraAgent and would otherwise
import torch for the file alone (2 s of CPU in each, most of the stack's start on two cores).
`load` builds the torch networks, for training and for ACTOR.
"""

import os
import pickle
import subprocess
import zipfile
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMAT = "maopose-policy"
VERSION = 1


def git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def save(path, agents, meta, optimizer=None, iteration=0):
    """Write atomically (a crash mid-write never leaves a broken checkpoint behind)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": FORMAT, "version": VERSION, "meta": meta, "state_dict": agents.state_dict(),
           "iteration": iteration, "optimizer": optimizer.state_dict() if optimizer else None}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(doc, tmp)
    os.replace(tmp, path)


def build_agents(meta):
    from .agents import Agents
    from .camera_agent import fused_state

    return Agents(meta["cameras"], meta["feature_shape"], meta["grid_hw"], meta["elevation_span_rad"],
                  shared=meta["shared"], hidden=meta["hidden"], prophet=meta.get("prophet", False),
                  activation=meta.get("encoder_activation", "relu"),  # checkpoints before the option: relu
                  fused=fused_state(meta))


def check(path, meta, feature_shape=None, cameras=None):
    if feature_shape is not None and tuple(meta["feature_shape"]) != tuple(feature_shape):
        raise InputError(f"{path}: trained on features of shape {tuple(meta['feature_shape'])}, "
                         f"the backbone gives {tuple(feature_shape)}")
    if cameras is not None and meta["cameras"] != cameras:
        raise InputError(f"{path}: trained for {meta['cameras']} cameras, asked for {cameras}")


# torch.save's storage classes (the pickle names them; the bytes lie in the zip) as numpy dtypes
_STORAGE_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
                   "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_}


def _rebuild_tensor(storage, offset, size, stride, *_):
    """torch._utils._rebuild_tensor_v2, as a numpy array (offset and strides count elements)."""
    view = np.lib.stride_tricks.as_strided(storage[offset:], tuple(size),
                                           tuple(s * storage.itemsize for s in stride))
    return np.array(view)


class _Unpickler(pickle.Unpickler):
    """torch.save's pickle with its tensors as numpy arrays: the zip format torch documents
    (data.pkl, each storage's bytes in data/<key>). Written here because no library but torch
    reads it; a test holds it to torch.load on every shipped checkpoint."""

    def __init__(self, archive, root):
        super().__init__(archive.open(f"{root}/data.pkl"))
        self.archive, self.root = archive, root

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _STORAGE_DTYPES[name]
        if module.split(".")[0] == "torch":
            raise pickle.UnpicklingError(f"holds a {module}.{name}, which only torch reads")
        return super().find_class(module, name)

    def persistent_load(self, pid):
        _, dtype, key, _location, numel = pid
        return np.frombuffer(self.archive.read(f"{self.root}/data/{key}"), dtype, numel)


def read(path, feature_shape=None, cameras=None):
    """The checkpoint's document, its tensors as numpy arrays, without torch. Refuses, with one line
    naming the file, a checkpoint that is missing, corrupt, of another format, or trained for
    another feature shape or camera count."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        with zipfile.ZipFile(path) as archive:
            root = archive.namelist()[0].split("/")[0]
            if archive.read(f"{root}/byteorder") != b"little":
                raise ValueError("big-endian")
            doc = _Unpickler(archive, root).load()
    except Exception as exc:  # zipfile and pickle raise many types for a damaged file
        first_line = (str(exc).splitlines() or [""])[0]
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {first_line})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not a {FORMAT} checkpoint")
    check(path, doc["meta"], feature_shape, cameras)
    return doc


def _as_torch(value):
    """A document read by `read` with torch tensors in place of its arrays (an optimizer's state)."""
    import torch

    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    if isinstance(value, dict):
        return type(value)((k, _as_torch(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return type(value)(_as_torch(v) for v in value)
    return value


def networks(path, doc):
    """The torch networks of a document `read` from `path`."""
    try:
        agents = build_agents(doc["meta"])
    except InputError as exc:  # e.g. an encoder activation this version does not have
        raise InputError(f"{path}: {exc}") from None
    try:
        agents.load_state_dict(_as_torch(doc["state_dict"]))
    except (RuntimeError, KeyError) as exc:
        raise InputError(f"{path}: weights do not fit the network ({str(exc).splitlines()[0]})") from None
    return agents.eval()


def load(path, feature_shape=None, cameras=None):
    """(agents, doc): the torch networks and the document (its optimizer state as tensors), with
    `read`'s checks."""
    doc = read(path, feature_shape, cameras)
    agents = networks(path, doc)
    doc["optimizer"] = _as_torch(doc["optimizer"])
    return agents, doc
