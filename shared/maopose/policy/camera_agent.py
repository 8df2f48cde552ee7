"""One camera's agent, as the agent service and the in-process planner both run it: the heavy
encoding when the camera's feature arrives, then, when Consensus reaches it, a plan from what the
earlier agents planned (only the small heads depend on them).

The plan runs the policy head in numpy: three small matrix products take ~50 us there, against
~2 ms of torch dispatch in a process woken from idle, and Consensus waits on every agent in turn.
The encoding runs in numpy too (`Encoder`): 0.45 ms in a process woken from idle against torch's
1.1 ms, and the last agent's encoding is what the round waits for.
All of the first layer but C1's part is computed at the encoding, and from the head's output on
the plan works in plain floats: in a process whose caches went cold since the last tick, each
numpy call on an array of one costs 10-30 us.
Nothing here imports torch: with checkpoint.read, an agent process starts without its 2 s import.
"""

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .consensus import heard_c1
from .fused_view import local_c3


def _elu(x):
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


# the encoder activations of networks.ENCODER_ACTIVATIONS, as networks builds them (torch's defaults)
_ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0.0), "elu": _elu,
                "leaky_relu": lambda x: np.maximum(x, np.float32(0.01) * x)}


def check_encoder_activation(name):
    """Refuse an encoder activation this version has no numpy form (and no torch module) of."""
    if name not in _ACTIVATIONS:
        raise InputError(f"encoder activation {name!r}: expected one of {', '.join(_ACTIVATIONS)}")


STATES = ("paper", "fused")  # the agent's own view (S_i), or that and C3 (policy/fused_view.py)


def fused_state(meta):
    """Whether a checkpoint's agents read C3 (checkpoints before the option: the paper's state)."""
    state = meta.get("state", "paper")
    if state not in STATES:
        raise InputError(f"agent state {state!r}: expected one of {', '.join(STATES)}")
    return state == "fused"


@dataclass
class PolicyWeights:
    """One PolicyNet's weights in numpy, as CameraAgent runs them."""
    convs: list             # the encoder's two convolutions: (weight (out, in, 3, 3), bias (out,))
    head: list              # the head's three linear layers: (weight (in, out), bias (out,))
    transition: list        # the Prophet's transition (two linear layers, as the head's), or None
    activation: str         # the encoder's
    elevation_span: float   # rad
    fused: bool = False     # the state ends with C3


def policy_weights(state_dict, meta, index):
    """Agent `index`'s network (its own, or the one all share) from a checkpoint's state dict of
    numpy arrays (checkpoint.read) and meta."""
    prefix = f"nets.{0 if meta['shared'] else index}."
    activation = meta.get("encoder_activation", "relu")  # checkpoints before the option: relu
    check_encoder_activation(activation)

    def layer(name, transpose=False):
        w, b = (np.asarray(state_dict[f"{prefix}{name}.{part}"], np.float32) for part in ("weight", "bias"))
        return (np.ascontiguousarray(w.T), b) if transpose else (w, b)

    convs = [layer("encoder.0"), layer("encoder.3")]
    head = [layer(f"head.{k}", True) for k in (0, 2, 4)]
    transition = [layer(f"prophet.transition.{k}", True) for k in (0, 2)] if meta.get("prophet") else None
    return PolicyWeights(convs, head, transition, activation, float(meta["elevation_span_rad"]), fused_state(meta))


def check_fits(weights, feature_shape, grid_hw):
    """Raise ValueError where `weights` do not make a network for these features and this grid
    (as torch's load_state_dict would): a zero state through every layer."""
    z = Encoder([weights])(np.zeros((1, *feature_shape), np.float32))[0]
    x = np.zeros((1, z.shape[1] + (3 if weights.fused else 2) * grid_hw[0] * grid_hw[1] + 2), np.float32)
    for w, b in (weights.transition or []) + weights.head:
        x = x @ w + b
    if x.shape != (1, 3):
        raise ValueError(f"the head gives {x.shape[1]} outputs, not 3")


class Encoder:
    """PolicyNet's encoder (Conv 3x3 same, activation, max-pool 2x2, Conv 3x3 same, activation,
    flatten) in numpy, for one agent or for several at once (each with its own weights: a process
    serving several agents encodes a tick's features in one pass, as many numpy calls as one). Each
    3x3 convolution is nine batched matrix products over one zero-padded copy of the input,
    flattened so that a tap's shift is an offset into it: BLAS reads every tap in place (an im2col
    copy of the input, or torch's own, touches ~250 KB more memory, which is what costs in a process
    whose caches went cold since the last tick)."""

    def __init__(self, weights):
        """`weights`: each agent's PolicyWeights (the same activation in all)."""
        if not all(w.ndim == 4 and w.shape[2:] == (3, 3) for ws in weights for w, _ in ws.convs):
            raise ValueError("the encoder's convolutions are not 3x3")
        self.layers = [self._taps([ws.convs[k] for ws in weights]) for k in (0, 1)]
        self.activation = _ACTIVATIONS[weights[0].activation]

    @staticmethod
    def _taps(convs):
        """(A, 9, out, in) taps (tap = 3 dy + dx) and (A, out, 1) biases of A agents' convolutions."""
        w = np.stack([weight for weight, _ in convs])        # (A, out, in, 3, 3)
        taps = np.ascontiguousarray(w.transpose(0, 3, 4, 1, 2).reshape(len(convs), 9, *w.shape[1:3]))
        return taps, np.stack([bias for _, bias in convs])[:, :, None]

    def _conv(self, x, taps, bias):
        """A 3x3 'same' convolution and the activation, (A, c, h, w) -> (A, out, h, w)."""
        a, c, h, w = x.shape
        row = w + 2
        padded = np.zeros((a, c, (h + 3) * row), np.float32)  # a spare row keeps the last tap's slice in bounds
        padded.reshape(a, c, h + 3, row)[:, :, 1:h + 1, 1:w + 1] = x
        out = taps[:, 0] @ padded[:, :, :h * row]
        for k in range(1, 9):                                    # the kernel's taps, not pixels
            shift = (k // 3) * row + k % 3
            out += taps[:, k] @ padded[:, :, shift:shift + h * row]
        out += bias
        return self.activation(out.reshape(a, -1, h, row)[..., :w])

    def __call__(self, features):
        """(A, C, H, W), agent a's feature at a -> (A, 1, 4 * (H // 2) * (W // 2)) float32, each as
        PolicyNet.encode."""
        y = self._conv(features, *self.layers[0])
        h, w = y.shape[2] // 2 * 2, y.shape[3] // 2 * 2
        y = np.maximum(np.maximum(y[..., 0:h:2, 0:w:2], y[..., 0:h:2, 1:w:2]),
                       np.maximum(y[..., 1:h:2, 0:w:2], y[..., 1:h:2, 1:w:2]))
        return self._conv(y, *self.layers[1]).reshape(len(features), 1, -1)


@dataclass
class Plan:
    viewpoint: int
    azimuth: float      # global direction the agent chose, rad
    elevation: float
    logp: float         # log-probability of the chosen offsets (the mode at evaluation)


class CameraAgent:
    def __init__(self, weights, index, dome, kappa, communicate=True):
        """`weights`: this agent's PolicyWeights."""
        self.weights, self.index, self.dome = weights, index, dome
        self.kappa, self.communicate = tuple(kappa), communicate
        self.local_bins, self.local_c2 = dome.local_bins()
        self.tick = None
        self.encode = Encoder([weights])
        self.head, self.transition = weights.head, weights.transition
        # the first layer's rows for C1, the only input the earlier agents' plans change, and for C3,
        # which comes with the plan query: S_i = [z, C1, C2 / 4, N1 / 10, N2 (, C3)]
        hw, state_size = dome.grid_h * dome.grid_w, self.head[0][0].shape[0]
        self.fused = weights.fused
        z_size = state_size - (3 if self.fused else 2) * hw - 2
        self.c1_rows = slice(z_size, z_size + hw)
        self.u_rows = slice(z_size + hw, z_size + 2 * hw + 2)
        self.c3_rows = slice(z_size + 2 * hw + 2, state_size)
        self.elevation_span = weights.elevation_span
        # log-density of a von Mises at its mode: -log(2 pi I0(kappa)) + kappa (numpy's I0, not
        # scipy's i0e: scipy.special alone took 0.16 s of every agent's start; kappa stays far below
        # I0's float64 overflow near 700)
        self.logp_mode = float(sum(-np.log(2 * np.pi) - np.log(np.i0(k)) + k for k in self.kappa))

    def ingest(self, tick, feature, n_people, viewpoint, first, z=None):
        """Encode this tick's feature (C, H, W) seen from `viewpoint` (or take its encoding `z`, made
        with other agents' by an Encoder of several)."""
        self.z = self.encode(feature[None])[0] if z is None else z
        self.viewpoint = int(viewpoint)
        self.c1_own = np.zeros((1, self.dome.grid_h, self.dome.grid_w), np.float32)
        self.c1_own.reshape(1, -1)[0, self.local_bins[viewpoint, viewpoint]] = 1.0
        # the state S_i as PolicyNet.plan assembles it: [z, C1, C2 / 4, N1 / 10, N2]
        self.u = np.concatenate([self.local_c2[viewpoint].reshape(1, -1) / 4.0,
                                 [[float(n_people) / 10.0, float(first)]]], 1).astype(np.float32)
        if self.transition is None:  # all of the first layer but C1's (and C3's) part, now rather than in Consensus
            w, b = self.head[0]
            self.first_layer_but_c1 = self.z @ w[:self.c1_rows.start] + self.u @ w[self.u_rows] + b
        self.tick = tick

    def c3(self, sight):
        """C3 (h, w) from the viewpoints' share of the fused people (fused_view.viewpoint_sight)."""
        return local_c3(self.dome, sight, [self.viewpoint])[0]

    def heard(self, earlier):
        """C1 (1, h, w) after the earlier agents' planned viewpoints."""
        return heard_c1(self.c1_own, np.array([self.viewpoint]), np.asarray(earlier, int).reshape(1, -1),
                        self.local_bin, self.communicate)

    def local_bin(self, observer, viewpoint):
        return self.local_bins[observer, viewpoint]

    def plan(self, c1, sight=None):
        """The mode of the policy given C1 (1, h, w) and, for the fused state, the viewpoints' share
        of the fused people its C3 comes from (`sight` (V,), fused_view.viewpoint_sight)."""
        if self.fused and sight is None:
            raise ValueError(f"agent {self.index} reads C3: a plan needs the last fused people")
        (w, b), layers = self.head[0], self.head[1:]
        c3 = [self.c3(sight).reshape(1, -1)] if self.fused else []
        if self.transition is None:
            x = self.first_layer_but_c1 + c1.reshape(1, -1) @ w[self.c1_rows]
            if c3:
                x = x + c3[0] @ w[self.c3_rows]
        else:  # the actor acts on the Prophet's next state: S + transition(S), ELU between its layers
            state = np.concatenate([self.z, c1.reshape(1, -1), self.u] + c3, 1)
            (w1, b1), (w2, b2) = self.transition
            x = (state + _elu(state @ w1 + b1) @ w2 + b2) @ w + b
        for w, b in layers:
            x = np.maximum(x, 0.0) @ w + b
        out = x[0].tolist()
        # plain floats from here: numpy calls on arrays of one cost more than the head
        az = (float(self.dome.azimuth[self.viewpoint]) + math.atan2(out[1], out[0] + 1e-6)) % (2 * math.pi)
        el = float(self.dome.elevation[self.viewpoint]) + math.tanh(out[2]) * self.elevation_span
        return Plan(self.dome.snap_one(az, el), az, el, self.logp_mode)
