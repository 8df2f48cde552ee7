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


def backend_options(args):
    """A backend's options from a service's flags: the sim backend's --detector overrides."""
    from ..world.detector import DetectorConfig
    return {"detector": DetectorConfig.from_overrides(args.detector)} if args.detector else {}


def make_backend(name, **options):
    from . import sim
    backends = {sim.SimBackend.name: sim.SimBackend}
    if name not in backends:
        raise InputError(f"--backend {name!r}: expected one of {', '.join(backends)}")
    return backends[name](**options)
