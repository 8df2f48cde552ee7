"""ACTOR's frozen-frame rollout: one agent takes N views of a frame one after another, each chosen
from what the views so far saw. The ACTOR planner (evaluation) and its trainer both run it."""

import numpy as np
import torch

from ..metrics import visibility_reward
from ..train.rewards import COLLISION_PENALTY
from .observation import observe


def choose_views(agents, dome, look, start, n_views, kappa, sample):
    """One frozen-frame rollout for B scenes. look(viewpoints (B,)) -> (detections (B, P, J, 3),
    feature (B, C, H, W)) of those views at the frame. Returns the views (B, N), log-probs (B, N-1),
    per-step rewards (B, N-1) and the detections of the N views (B, N, P, J, 3)."""
    B = len(start)
    local_bins = dome.local_bins()[0]
    views = [np.asarray(start)]
    dets, feat = look(views[0])
    seen = [dets]
    logps, penalties = [], []
    for k in range(n_views - 1):
        here = views[-1]
        obs = observe(dome, here[:, None], dets[:, None], feat[:, None], first=k == 0)
        c1 = np.zeros((B, dome.grid_h * dome.grid_w), np.float32)
        for v in views:  # the views taken so far, in the frame of the current one
            np.add.at(c1, (np.arange(B), local_bins[here, v]), 1.0)
        obs.c1 = c1.reshape(B, 1, dome.grid_h, dome.grid_w)
        target, logp, _ = agents.act(obs, here[:, None], dome, lambda a, b: local_bins[a, b], kappa,
                                  sample=sample, communicate=False)
        target = target[:, 0]
        penalties.append(COLLISION_PENALTY * (np.stack(views, 1) == target[:, None]).any(1))
        views.append(target)
        logps.append(logp[:, 0])
        dets, feat = look(target)
        seen.append(dets)
    seen = np.stack(seen, 1)
    rewards = np.stack(penalties, 1).astype(np.float32)
    rewards[:, -1] += visibility_reward(seen)
    return np.stack(views, 1), torch.stack(logps, 1), rewards, seen
