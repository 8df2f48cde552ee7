"""What an agent observes: S_i = (B_i, U_i), U_i = (C1_i, C2_i, N1_i, N2_i), for many scenes at once."""

from dataclasses import dataclass

import numpy as np

from ..world import features


@dataclass
class Observation:
    feature: np.ndarray   # (B, N, C, H, W) float32, the backbone's feature map
    c1: np.ndarray        # (B, N, h, w) own position (Consensus adds earlier agents' plans)
    c2: np.ndarray        # (B, N, h, w) available viewpoints per bin, in the agent's local frame
    n1: np.ndarray        # (B, N) people this agent detects
    n2: np.ndarray        # (B, N) 1 on the first frame of an episode


def observe(dome, viewpoints, detections, feature, first):
    """viewpoints (B, N), detections (B, N, P, J, 3), feature (B, N, C, H, W)."""
    B, N = viewpoints.shape
    local_bins, local_c2 = dome.local_bins()
    c1 = np.zeros((B * N, dome.grid_h * dome.grid_w), np.float32)
    c1[np.arange(B * N), local_bins[viewpoints, viewpoints].ravel()] = 1.0
    n1 = features.people_detected(detections)
    return Observation(np.asarray(feature, np.float32), c1.reshape(B, N, dome.grid_h, dome.grid_w),
                       local_c2[viewpoints], n1, np.full((B, N), float(first), np.float32))
