"""The agent's policy network (MAO-Pose, Figure 3) and the von Mises action heads.

encode(B) runs the convolutional trunk on the feature map alone: it is the heavy part and needs
nothing from other agents, so it runs as soon as a feature arrives. plan(z, U) is the light part that
depends on Consensus (C1 holds the earlier agents' plans).
"""

import torch
from torch import nn
from torch.distributions import VonMises

from .camera_agent import check_encoder_activation


# The encoder's activation. ReLU is the paper's; with Consensus most ReLU units of a trained encoder
# never fire again. ELU and leaky ReLU keep them alive: the agents then read their images, and
# plan no better (docs/BENCHMARKS.md, "An encoder that cannot die").
ENCODER_ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}


def encoder_activation(name):
    check_encoder_activation(name)  # one list of names for the torch and the numpy forms
    return ENCODER_ACTIVATIONS[name]


class Prophet(nn.Module):
    """Value, outcome and transition modules (MAO-Pose's Prophet): FC-512-1 heads with ELU for the
    return and the next reward, and a two-layer transition of the state's size with a residual that
    predicts the next state. Placed before the actor: the actor acts on the predicted next state."""

    def __init__(self, state_size, hidden=512):
        super().__init__()
        self.value = nn.Sequential(nn.Linear(state_size, hidden), nn.ELU(), nn.Linear(hidden, 1))
        self.outcome = nn.Sequential(nn.Linear(state_size, hidden), nn.ELU(), nn.Linear(hidden, 1))
        self.transition = nn.Sequential(nn.Linear(state_size, state_size), nn.ELU(),
                                        nn.Linear(state_size, state_size))

    def next_state(self, state):
        return state + self.transition(state)


class PolicyNet(nn.Module):
    def __init__(self, feature_shape, grid_hw, elevation_span_rad, hidden=256, prophet=False,
                 activation="relu", fused=False):
        """fused: the state also holds C3 (policy/fused_view.py), after the paper's S_i."""
        super().__init__()
        act = encoder_activation(activation)
        C, H, W = feature_shape
        h, w = grid_hw
        self.feature_shape, self.grid_hw, self.activation = tuple(feature_shape), tuple(grid_hw), activation
        self.fused = fused
        self.elevation_span = float(elevation_span_rad)
        self.encoder = nn.Sequential(
            nn.Conv2d(C, 8, 3, padding=1), act(), nn.MaxPool2d(2),
            nn.Conv2d(8, 4, 3, padding=1), act(), nn.Flatten())
        self.state_size = 4 * (H // 2) * (W // 2) + (3 if fused else 2) * h * w + 2
        self.prophet = Prophet(self.state_size) if prophet else None
        self.head = nn.Sequential(
            nn.Linear(self.state_size, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden // 2), nn.ReLU(),
            nn.Linear(hidden // 2, 3))  # azimuth as (cos, sin), elevation offset
        # Start by staying put: with random weights the mean azimuth offset is an arbitrary angle for
        # every state, and the cameras learned to jump across the dome each tick (CamDist ~380 cm).
        # A mean offset near 0 makes movement something exploration finds worth it.
        with torch.no_grad():
            self.head[-1].weight.mul_(0.1)
            self.head[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.0]))

    def encode(self, feature):
        return self.encoder(feature)

    def plan(self, z, c1, c2, n1, n2, c3=None):
        """Mean azimuth and elevation offsets (rad) in the agent's local frame, and the state S_i."""
        parts = [z, c1.flatten(1), c2.flatten(1) / 4.0, n1[:, None] / 10.0, n2[:, None]]
        state = torch.cat(parts + [c3.flatten(1)] if self.fused else parts, dim=1)
        out = self.head(self.prophet.next_state(state) if self.prophet is not None else state)
        loc_az = torch.atan2(out[:, 1], out[:, 0] + 1e-6)
        loc_el = torch.tanh(out[:, 2]) * self.elevation_span
        return loc_az, loc_el, state


def action_distributions(loc_az, loc_el, kappa_az, kappa_el):
    """The two von Mises distributions of an agent's action (torch's, sampled and scored there)."""
    return (VonMises(loc_az, torch.full_like(loc_az, kappa_az)),
            VonMises(loc_el, torch.full_like(loc_el, kappa_el)))

