"""A batched environment: many scenes at once, each with N camera agents on the dome.

Per step every agent observes its quasi feature map B_i and U_i = (C1_i, C2_i, N1_i, N2_i) in its
local azimuth frame, the cameras move to the viewpoints given, the new frame is captured and
reconstructed, and each agent gets r_i = Q + P_i (see rewards.py). What every viewpoint sees in a
scene is computed once (with the undistorted coords and feature maps), so a step is gathers plus one
batched triangulation.
"""

import numpy as np

from ..fusion.reconstruct import FusionConfig, Reconstructor, triangulate_normalized
from ..fusion.triangulation import Cameras, _weights, undistort
from ..metrics import joint_errors_mm, visibility_reward
from ..policy.observation import observe
from ..skeleton import J
from ..world import features
from .rewards import COLLISION_PENALTY, check_credit, movement_penalty, shared_reward


class _SceneCache:
    """Per-viewpoint observation of every frame of one world, in the arrays a step gathers from."""

    def __init__(self, world, min_confidence):
        d = world.dome
        cams = Cameras.from_dome(d, np.arange(d.size))
        T, P = world.frames, world.people.count
        self.detections = np.empty((T, d.size, P, J, 3), np.float32)
        self.xy = np.empty((T, d.size, P * J, 2))
        self.w = np.empty((T, d.size, P * J))
        resolution = tuple(d.resolution[0])
        # A viewpoint's feature map depends on nothing but (frame, viewpoint): render each once.
        self.feature = np.empty((T, d.size) + features.feature_shape(resolution).as_tuple(), features.WIRE_DTYPE)
        for t in range(T):
            obs = world.observe(t)
            pts = obs.detections.reshape(d.size, P * J, 3)
            self.detections[t] = obs.detections
            self.xy[t] = undistort(pts[..., :2], cams.K, cams.dist)
            self.w[t] = _weights(pts, min_confidence)[0]
            self.feature[t] = features.render(obs.detections, obs.depth_cm, resolution)
        self.truth, self.valid = world.people.joints_cm, world.people.valid
        world.forget()  # these arrays hold everything a step needs; no second copy in the world


class BatchedEnv:
    def __init__(self, worlds, n_cameras, fusion=FusionConfig(), seed=0, reward="visibility",
                 movement=False, episode_steps=None, rollouts_per_scene=1, credit="team"):
        """worlds: one World per scene, all on the same dome with the same number of people.
        reward: visibility (self-supervised Q) or supervised (1 - MPJPE / 200 mm); movement: add the
        movement penalty; credit: which Q an agent is paid (rewards.CREDITS); episode_steps:
        episodes of this many steps from a random start frame;
        rollouts_per_scene: K environments per scene (env b plays scene b // K) that start an
        episode alike, so that a trainer can compare their returns with each other."""
        self.worlds, self.n = worlds, n_cameras
        self.dome = worlds[0].dome
        self.dome.check_cameras(n_cameras)
        self.K = rollouts_per_scene
        self.B = len(worlds) * self.K
        self.fusion = fusion
        self.reward_kind, self.movement, self.episode_steps = reward, movement, episode_steps
        check_credit(credit, reward)
        self.credit = credit
        self.rng = np.random.default_rng(seed)
        self.caches = [cache for w in worlds for cache in [_SceneCache(w, fusion.min_confidence)] * self.K]
        self.cams = Cameras.from_dome(self.dome, np.arange(self.dome.size))
        self.feature_shape = features.feature_shape(tuple(self.dome.resolution[0]))
        self.frames = min(w.frames for w in worlds)

    # --- the episode -------------------------------------------------------------------------------
    def reset(self, viewpoints=None, start=None):
        """Start an episode at frame `start` (0, or random when episodes are shorter than the scenes)
        with the cameras at `viewpoints` (B, N), or at random distinct ones (the same in the K
        rollouts of a scene)."""
        if start is None:
            last = self.frames - 1 - (self.episode_steps or self.frames)
            start = int(self.rng.integers(0, last + 1)) if last > 0 else 0
        self.t = self.start = start
        self.recon = Reconstructor(self.fusion, self.worlds[0].people.fps)
        if viewpoints is None:
            viewpoints = np.stack([self.rng.choice(self.dome.size, self.n, replace=False)
                                   for _ in range(self.B // self.K)]).repeat(self.K, axis=0)
        self.viewpoints = np.asarray(viewpoints)
        self._capture()
        return self._observation(first=True)

    def step(self, viewpoints):
        """Move camera i of env b to viewpoints[b, i]; returns observation, rewards (B, N), done, info."""
        viewpoints = np.asarray(viewpoints)
        previous = self.viewpoints
        self.viewpoints = viewpoints
        self.t += 1
        q, mpjpe = self._capture()
        shared = (viewpoints[:, :, None] == viewpoints[:, None, :]).sum(-1) > 1
        distance = self.dome.geodesic_cm(previous, viewpoints)
        reward = shared_reward(self.reward_kind, q, mpjpe)[:, None]
        if self.credit != "team":
            own = reward - self._q_had_stayed(previous)
            reward = own if self.credit == "difference" else reward + own
        reward = reward + COLLISION_PENALTY * shared
        if self.movement:
            reward = reward + movement_penalty(distance, self.dome.spacing_cm)
        done = self.t >= self.frames - 1 or (
            self.episode_steps is not None and self.t - self.start >= self.episode_steps)
        info = {"mpjpe_mm": mpjpe, "q": q, "collisions": shared, "distance_cm": distance}
        return self._observation(first=False), reward.astype(np.float32), done, info

    # --- internals ---------------------------------------------------------------------------------
    def _gather(self, name):
        return np.stack([getattr(c, name)[self.t, v] for c, v in zip(self.caches, self.viewpoints)])

    def _capture(self):
        """Capture frame t at the current viewpoints, reconstruct it; Q and MPJPE per env."""
        xy, w = self._gather("xy"), self._gather("w")                      # (B, N, P*J, ...)
        vp = self.viewpoints
        Xn = triangulate_normalized(self.cams.P[vp], xy, w, self.cams.focal_px[vp], self.fusion)
        X = Xn * self.cams.scale_cm + self.cams.center_cm
        P = self.caches[0].truth.shape[1]
        estimate = self.recon.integrate(X.reshape(self.B, P, J, 3))
        truth = np.stack([c.truth[self.t] for c in self.caches])
        valid = np.stack([c.valid[self.t] for c in self.caches])
        errors = joint_errors_mm(estimate, truth, valid)
        mpjpe = np.nanmean(errors.reshape(self.B, -1), axis=1)
        self._dets = self._gather("detections")                            # (B, N, P, J, 3)
        q = visibility_reward(self._dets)
        return q, mpjpe

    def _q_had_stayed(self, previous):
        """(B, N) Q of this frame had camera i alone stayed at its previous viewpoint."""
        N = previous.shape[1]
        stayed = np.stack([c.detections[self.t, v] for c, v in zip(self.caches, previous)])  # (B, N, P, J, 3)
        each = np.repeat(self._dets[:, None], N, axis=1)                                     # (B, N, N, P, J, 3)
        each[:, np.arange(N), np.arange(N)] = stayed
        return visibility_reward(each)

    def _observation(self, first):
        return observe(self.dome, self.viewpoints, self._dets, self._gather("feature"), first)

    def local_bin(self, observer, viewpoint):
        """Bin of `viewpoint` in the local frame of a camera at `observer` (for Consensus)."""
        return self.dome.local_bins()[0][observer, viewpoint]
