"""What an agent observes: S_i = (B_i, U_i), U_i = (C1_i, C2_i, N1_i, N2_i), for many scenes at once;
with the fused state, also C3_i (policy/fused_view.py)."""

from dataclasses import dataclass

import numpy as np

from ..world import features
from .fused_view import local_c3


@dataclass
class Observation:
    feature: np.ndarray   # (B, N, C, H, W) float32, the backbone's feature map
    c1: np.ndarray        # (B, N, h, w) own position (Consensus adds earlier agents' plans)
    c2: np.ndarray        # (B, N, h, w) available viewpoints per bin, in the agent's local frame
    n1: np.ndarray        # (B, N) people this agent detects
    n2: np.ndarray        # (B, N) 1 on the first frame of an episode
    c3: np.ndarray = None  # (B, N, h, w) what the last fused people say each bin would see (fused state)


def observe(dome, viewpoints, detections, feature, first, sight=None):
    """viewpoints (B, N), detections (B, N, P, J, 3), feature (B, N, C, H, W); sight (B, V): each
    viewpoint's share of the fused people (fused_view.viewpoint_sight), for the fused state."""
    B, N = viewpoints.shape
    local_bins, local_c2 = dome.local_bins()
    c1 = np.zeros((B * N, dome.grid_h * dome.grid_w), np.float32)
    c1[np.arange(B * N), local_bins[viewpoints, viewpoints].ravel()] = 1.0
    n1 = features.people_detected(detections)
    return Observation(np.asarray(feature, np.float32), c1.reshape(B, N, dome.grid_h, dome.grid_w),
                       local_c2[viewpoints], n1, np.full((B, N), float(first), np.float32),
                       None if sight is None else local_c3(dome, sight, viewpoints))
