"""A trained checkpoint as a planner for `maopose eval`: agents acting through Consensus on what
their cameras saw at the previous frame (evaluation takes the mode of each action).

Each agent runs as the agent service runs it (CameraAgent, one camera's float16 feature at a time),
so that an in-process evaluation and a distributed run choose the same viewpoints.
"""

import numpy as np

from ..baselines import Planner, fixed_rig, formation, make_baseline, match_identities
from ..errors import InputError
from ..world import features
from . import checkpoint
from .camera_agent import CameraAgent, check_fits, fused_state, policy_weights
from .consensus import consensus_round
from .fused_view import viewpoint_sight


class LearnedPlanner(Planner):
    """The camera agents of a checkpoint, in numpy (no torch in the process)."""
    plans_in_agents = True  # the stack runs them as agent services
    def __init__(self, path, doc=None):
        self.path = path
        self.doc = doc or checkpoint.read(path)
        meta = self.doc["meta"]
        self.name, self.meta = meta["variant"], meta
        self.communicate = meta["variant"] != "nocomm"
        self.kappa = tuple(meta["kappa"])
        self.camera_agents_fused = fused_state(meta)  # their plan queries carry the fused people
        for i in range(1 if meta["shared"] else meta["cameras"]):
            try:
                check_fits(self.weights(i), meta["feature_shape"], meta["grid_hw"])
            except InputError as exc:  # an encoder activation this version does not have
                raise InputError(f"{path}: {exc}") from None
            except (KeyError, ValueError) as exc:
                raise InputError(f"{path}: weights do not fit the network ({type(exc).__name__}: {exc})") from None

    def check(self, dome, n_cameras):
        """Refuse a dome whose images give features of another shape, or another camera count."""
        resolution = tuple(dome.resolution[0])
        checkpoint.check(self.path, self.meta, features.feature_shape(resolution).as_tuple(), n_cameras)
        return resolution

    def reset(self, world, n_cameras, rng):
        super().reset(world, n_cameras, rng)
        self.resolution = self.check(world.dome, n_cameras)
        if self.camera_agents_fused and world.target is not None:
            raise InputError(f"{self.path}: agents of the fused state plan on the studio's fixed dome, not on the "
                             "drones' virtual one")
        self.last = None
        # drones are launched in the follow controller's formation round their target (as they are
        # trained); the dome's cameras start anywhere
        self.initial = formation(self.dome, n_cameras) if world.target is not None else \
            rng.choice(self.dome.size, n_cameras, replace=False)
        self.camera_agents = [CameraAgent(self.weights(i), i, self.dome, self.kappa, self.communicate)
                              for i in range(n_cameras)]

    def weights(self, i):
        """Agent i's PolicyWeights."""
        return policy_weights(self.doc["state_dict"], self.meta, i)

    def observe(self, tick, viewpoints, observation):
        self.last = (tick, viewpoints, observation)

    def select(self, tick, previous, reconstructor):
        if previous is None or self.last is None:
            return self.initial
        seen_tick, vps, obs = self.last
        feat = features.render(obs.detections, obs.depth_cm, self.resolution).astype(features.WIRE_DTYPE)
        # the fused people, as pose3d carries them to the agents (float64, NaN where never seen)
        sight = viewpoint_sight(self.dome, reconstructor.memory) if self.camera_agents_fused else None
        return camera_round(self.camera_agents, seen_tick, feat, features.people_detected(obs.detections), vps,
                            self.communicate, sight)


def camera_round(camera_agents, tick, wire_features, n_people, viewpoints, communicate, sight=None):
    """One Consensus round of CameraAgents, as the agent services run it: each ingests its camera's
    float16 feature (N, C, H, W) seen from viewpoints (N,) at `tick`, then they plan in ID order
    (agents of the fused state with C3 from `sight`, fused_view.viewpoint_sight). Returns the targets (N,)."""
    for i, agent in enumerate(camera_agents):
        agent.ingest(tick, wire_features[i], n_people[i], viewpoints[i], first=tick == 0)
    c1 = np.stack([a.c1_own for a in camera_agents], 1)           # (1, N, h, w)
    targets, _ = consensus_round(lambda i, c1_i: np.array([camera_agents[i].plan(c1_i, sight).viewpoint]),
                                 c1, np.asarray(viewpoints)[None], camera_agents[0].local_bin, communicate)
    return targets[0]


class ActorPlanner(LearnedPlanner):
    """ACTOR: at each frame one agent takes the N views one after another, looking through each (frozen
    time); the set is then matched to the previous frame's cameras, as for the other baselines."""
    plans_in_agents = False  # one agent for all views: it plans in the coordinator
    def __init__(self, path, doc=None):
        super().__init__(path, doc)
        self.agents = checkpoint.networks(path, self.doc)  # ACTOR looks through views in torch

    def select(self, tick, previous, reconstructor):
        import torch

        from .actor import choose_views  # torch: only ACTOR's planner loads it

        def look(vps):
            obs = self.world.observe(tick, vps)
            return obs.detections, features.render(obs.detections, obs.depth_cm, self.resolution)

        # from a random first view each frame, as it was trained: starting from the previous frame's
        # first view with the mode actions is a fixed point, and the rig would never move
        start = self.rng.integers(0, self.dome.size, 1)
        with torch.no_grad():
            views, _, _, _ = choose_views(self.agents, self.dome, look, start, self.n, self.kappa, sample=False)
        return match_identities(self.dome, previous, views[0])


def load_planner(path):
    """The planner for a checkpoint: ACTOR's or the camera agents' (any variant)."""
    doc = checkpoint.read(path)
    kind = ActorPlanner if doc["meta"]["variant"] == "actor" else LearnedPlanner
    return kind(path, doc)


def make_planner(spec, world="dome"):
    """A baseline's name (of `world`'s baselines), `fixed=V,V,...` for a given static rig, or
    `maopose=PATH` / `actor=PATH` for a trained checkpoint (any variant)."""
    if spec.startswith("fixed="):
        return fixed_rig(spec)
    if "=" in spec:
        kind, path = spec.split("=", 1)
        if kind not in ("maopose", "actor"):
            raise InputError(f"--policy {spec!r}: expected fixed=V,V,... (a rig), or maopose=PATH or "
                             "actor=PATH (a checkpoint)")
        return load_planner(path)
    return make_baseline(spec, world)
