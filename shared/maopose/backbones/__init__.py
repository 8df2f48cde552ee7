"""2D backbones as swappable backends: a backend has a name, declares its feature shape, and turns
one camera's frame into 2D people and a feature map. Another backbone is a new module registered
here and a `--backend` flag, not an edit of the service."""

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass
class Inference:
    people: np.ndarray      # (n, J, 3) x_px, y_px, confidence of the detected people; NaN where missed
    ids: np.ndarray         # (n,) identity of each, when the backend knows it (else -1)
    id_space: int           # how many identities there are (0 when unknown)
    feature: np.ndarray     # (C, H, W) float16
    n_people: int


class Backend:
    name = "backend"

    def feature_shape(self, resolution_px):
        """(C, H, W) of the feature map for images of resolution (w, h)."""
        raise NotImplementedError

    def infer(self, frame):
        """A decoded `frame` message -> Inference."""
        raise NotImplementedError

    def infer_batch(self, frames):
        """The frames of one tick from the cameras a worker serves -> their Inferences, in order. A
        backend that batches (a network's forward pass over several images) overrides it."""
        return [self.infer(frame) for frame in frames]

    def warm_up(self, images):
        """Pay for the first passes (allocation, kernel choice) before the first tick: `images`
        a tick brings at once. A backend whose first pass is as fast as the rest does nothing."""


def backend_options(args):
    """A backend's options from a service's flags: the sim backend's --detector overrides."""
    from ..world.detector import DetectorConfig
    return {"detector": DetectorConfig.from_overrides(args.detector)} if args.detector else {}


BACKENDS = "sim | cnn[=PATH] | onnx=FILE"


def needs_images(spec):
    """Whether the backend of `spec` reads the frames' pixels (the world must then render them)."""
    return spec.split("=", 1)[0] in ("cnn", "onnx")


def check_backend(spec):
    """(name, path or None) of a backend spec; refused in one line where it names no backend or a
    file that is not there."""
    from pathlib import Path

    name, _, path = spec.partition("=")
    if not ((name == "sim" and not path) or name == "cnn" or (name == "onnx" and path)):
        raise InputError(f"--backend {spec!r}: expected {BACKENDS}")
    if path and not Path(path).is_file():
        raise InputError(f"--backend {spec}: {path}: no such file")
    return name, path or None


def make_backend(spec, threads=None, tta="none", **options):
    """The backend of `spec`: sim (the detector model on the true projections), cnn or cnn=PATH
    (Lightweight OpenPose in PyTorch: the shipped models/backbone-small.pt, a train-backbone
    checkpoint or the published one) or onnx=FILE (an exported network in onnxruntime)."""
    name, path = check_backend(spec)
    if name == "sim":
        from . import sim
        return sim.SimBackend(**options)
    from .cnn import make_cnn  # here: PyTorch or onnxruntime load only where a CNN runs
    return make_cnn(path, onnx=name == "onnx", threads=threads, tta=tta)
