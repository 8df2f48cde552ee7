"""Consensus (MAO-Pose, Algorithm 1): agents plan in ID order; after agent i plans, every later agent
j adds i's planned viewpoint to its C1 counter grid, in j's own local frame; then all commit at once.

One pure function for training, evaluation and the coordinator service. `communicate=False` is the
`nocomm` variant: every agent plans on its own C1 only.
"""

import numpy as np


def heard_c1(c1, current, earlier, local_bin, communicate=True):
    """An agent's C1 (B, h, w) after hearing the earlier agents' planned viewpoints `earlier` (B, k),
    each counted in the bin where it lies in this agent's local frame (its position `current` (B,))."""
    c1 = np.array(c1, dtype=np.float32, copy=True)
    B, h, w = c1.shape
    if communicate and earlier.shape[1]:
        rows = np.repeat(np.arange(B), earlier.shape[1])
        bins = local_bin(np.repeat(current, earlier.shape[1]), earlier.ravel())
        np.add.at(c1.reshape(B, h * w), (rows, bins), 1.0)
    return c1


def consensus_round(plan, c1, current, local_bin, communicate=True):
    """Run one round.

    plan(i, c1_i) -> (B,) planned viewpoints of agent i (and whatever else it returns, kept in order);
    c1 (B, N, h, w) each agent's own counter grid (not modified); current (B, N) viewpoints now;
    local_bin(observer (B,), viewpoint (B,)) -> (B,) flat bin of `viewpoint` in the frame of `observer`.
    Returns the planned viewpoints (B, N) and the list of what plan() returned.
    """
    B, N = np.shape(c1)[:2]
    current = np.asarray(current)
    targets = np.zeros((B, N), dtype=int)
    outputs = []
    for i in range(N):
        out = plan(i, heard_c1(c1[:, i], current[:, i], targets[:, :i], local_bin, communicate))
        targets[:, i] = out[0] if isinstance(out, tuple) else out
        outputs.append(out)
    return targets, outputs
