"""Policy checkpoints: the weights plus what they were trained on, checked when loaded."""

import os
import subprocess
from pathlib import Path

import torch

from ..errors import InputError
from .agents import Agents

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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": FORMAT, "version": VERSION, "meta": meta, "state_dict": agents.state_dict(),
           "iteration": iteration, "optimizer": optimizer.state_dict() if optimizer else None}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(doc, tmp)
    os.replace(tmp, path)


def build_agents(meta):
    return Agents(meta["cameras"], meta["feature_shape"], meta["grid_hw"], meta["elevation_span_rad"],
                  shared=meta["shared"], hidden=meta["hidden"], prophet=meta.get("prophet", False),
                  activation=meta.get("encoder_activation", "relu"))  # checkpoints before the option: relu


def check(path, meta, feature_shape=None, cameras=None):
    if feature_shape is not None and tuple(meta["feature_shape"]) != tuple(feature_shape):
        raise InputError(f"{path}: trained on features of shape {tuple(meta['feature_shape'])}, "
                         f"the backbone gives {tuple(feature_shape)}")
    if cameras is not None and meta["cameras"] != cameras:
        raise InputError(f"{path}: trained for {meta['cameras']} cameras, asked for {cameras}")


def load(path, feature_shape=None, cameras=None):
    """(agents, doc). Refuses, with one line naming the file, a checkpoint that is missing, corrupt,
    of another format, or trained for another feature shape or camera count."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not a {FORMAT} checkpoint")
    meta = doc["meta"]
    check(path, meta, feature_shape, cameras)
    try:
        agents = build_agents(meta)
    except InputError as exc:  # e.g. an encoder activation this version does not have
        raise InputError(f"{path}: {exc}") from None
    try:
        agents.load_state_dict(doc["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise InputError(f"{path}: weights do not fit the network ({str(exc).splitlines()[0]})") from None
    agents.eval()
    return agents, doc
