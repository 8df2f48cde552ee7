"""A trained checkpoint as a planner for `maopose eval`: agents acting through Consensus on what
their cameras saw at the previous frame (evaluation takes the mode of each action).

Each agent runs as the agent service runs it (CameraAgent, one camera's float16 feature at a time),
so that an in-process evaluation and a distributed run choose the same viewpoints.
"""

import numpy as np
import torch

from ..baselines import Planner, match_identities
from ..world import features
from . import checkpoint
from .camera_agent import CameraAgent
from .consensus import consensus_round


class LearnedPlanner(Planner):
    def __init__(self, path, loaded=None):
        self.path = path
        self.agents, self.doc = loaded or checkpoint.load(path)
        meta = self.doc["meta"]
        self.name, self.meta = meta["variant"], meta
        self.communicate = meta["variant"] != "nocomm"
        self.kappa = tuple(meta["kappa"])

    def check(self, dome, n_cameras):
        """Refuse a dome whose images give features of another shape, or another camera count."""
        resolution = tuple(dome.resolution[0])
        checkpoint.check(self.path, self.meta, features.feature_shape(resolution).as_tuple(), n_cameras)
        return resolution

    def reset(self, world, n_cameras, rng):
        super().reset(world, n_cameras, rng)
        self.resolution = self.check(world.dome, n_cameras)
        self.last = None
        self.initial = rng.choice(self.dome.size, n_cameras, replace=False)
        self.camera_agents = [CameraAgent(self.agents, i, self.dome, self.kappa, self.communicate)
                              for i in range(n_cameras)]

    def observe(self, tick, viewpoints, observation):
        self.last = (tick, viewpoints, observation)

    @torch.no_grad()
    def select(self, tick, previous, reconstructor):
        if previous is None or self.last is None:
            return self.initial
        seen_tick, vps, obs = self.last
        feat = features.render(obs.detections, obs.depth_cm, self.resolution).astype(features.WIRE_DTYPE)
        return camera_round(self.camera_agents, seen_tick, feat, features.people_detected(obs.detections), vps,
                            self.communicate)


def camera_round(camera_agents, tick, wire_features, n_people, viewpoints, communicate):
    """One Consensus round of CameraAgents, as the agent services run it: each ingests its camera's
    float16 feature (N, C, H, W) seen from viewpoints (N,) at `tick`, then they plan in ID order.
    Returns the targets (N,)."""
    for i, agent in enumerate(camera_agents):
        agent.ingest(tick, wire_features[i], n_people[i], viewpoints[i], first=tick == 0)
    c1 = np.stack([a.c1_own for a in camera_agents], 1)           # (1, N, h, w)
    targets, _ = consensus_round(lambda i, c1_i: np.array([camera_agents[i].plan(c1_i).viewpoint]),
                                 c1, np.asarray(viewpoints)[None], camera_agents[0].local_bin, communicate)
    return targets[0]


class ActorPlanner(LearnedPlanner):
    """ACTOR: at each frame one agent takes the N views one after another, looking through each (frozen
    time); the set is then matched to the previous frame's cameras, as for the other baselines."""

    @torch.no_grad()
    def select(self, tick, previous, reconstructor):
        from ..train.actor import choose_views

        def look(vps):
            obs = self.world.observe(tick, vps)
            return obs.detections, features.render(obs.detections, obs.depth_cm, self.resolution)

        start = self.initial[:1] if previous is None else previous[:1]
        views, _, _, _ = choose_views(self.agents, self.dome, look, start, self.n, self.kappa, sample=False)
        return match_identities(self.dome, previous, views[0])


def load_planner(path):
    """The planner for a checkpoint: ACTOR's or the camera agents' (any variant)."""
    loaded = checkpoint.load(path)
    kind = ActorPlanner if loaded[1]["meta"]["variant"] == "actor" else LearnedPlanner
    return kind(path, loaded)
