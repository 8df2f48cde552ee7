"""A batched environment: many scenes at once, each with N camera agents on the dome.

Per step every agent observes its quasi feature map B_i and U_i = (C1_i, C2_i, N1_i, N2_i) in its
local azimuth frame, the cameras move to the viewpoints given, the new frame is captured and
reconstructed, and each agent gets r_i = Q + P_i (see rewards.py); with the fused state, agents also
observe C3 from the step's reconstruction (policy/fused_view.py). What every viewpoint sees in a
scene is computed once (with the undistorted coords and feature maps), so a step is gathers plus one
batched triangulation. FlyingEnv is the drones' (world/drones.py): a drone is not where it was sent
but where it could fly to, so what it sees is imaged at each step from where it is.
"""

import numpy as np

from ..baselines import formation
from ..errors import InputError
from ..fusion.reconstruct import FusionConfig, Reconstructor, triangulate_normalized
from ..fusion.triangulation import _weights, undistort
from ..metrics import joint_errors_mm, visibility_per_person, visibility_reward
from ..policy.fused_view import viewpoint_sight
from ..policy.observation import observe
from ..skeleton import J
from ..world import features
from ..world.drones import Flight
from .rewards import COLLISION_PENALTY, check_credit, movement_penalty, shared_reward


class _SceneCache:
    """Per-viewpoint observation of every frame of one world, in the arrays a step gathers from, with
    the cameras of every viewpoint at every frame (the drones' viewpoints move with their target)."""

    def __init__(self, world, min_confidence, views=True):
        """views False: the truth only (an environment that images its cameras as they move)."""
        self.truth, self.valid = world.people.joints_cm, world.people.valid
        if not views:
            return
        d = world.dome
        cams = world.cameras(0)
        T, P = world.frames, world.people.count
        self.P = np.empty((T, d.size, 3, 4))
        self.center_cm = np.empty((T, 3))
        self.detections = np.empty((T, d.size, P, J, 3), np.float32)
        self.xy = np.empty((T, d.size, P * J, 2))
        self.w = np.empty((T, d.size, P * J))
        resolution = tuple(d.resolution[0])
        # A viewpoint's feature map depends on nothing but (frame, viewpoint): render each once.
        self.feature = np.empty((T, d.size) + features.feature_shape(resolution).as_tuple(), features.WIRE_DTYPE)
        for t in range(T):
            placed = world.cameras(t)
            self.P[t], self.center_cm[t] = placed.P, placed.center_cm
            obs = world.observe(t)
            pts = obs.detections.reshape(d.size, P * J, 3)
            self.detections[t] = obs.detections
            self.xy[t] = undistort(pts[..., :2], cams.K, cams.dist)
            self.w[t] = _weights(pts, min_confidence)[0]
            self.feature[t] = features.render(obs.detections, obs.depth_cm, resolution)
        world.forget()  # these arrays hold everything a step needs; no second copy in the world


class BatchedEnv:
    cached = True   # every viewpoint's view of every frame computed beforehand

    def __init__(self, worlds, n_cameras, fusion=FusionConfig(), seed=0, reward="visibility",
                 movement=False, episode_steps=None, rollouts_per_scene=1, credit="team", fused=False):
        """worlds: one World per scene, all on the same dome with the same number of people.
        reward: visibility (self-supervised Q) or supervised (1 - MPJPE / 200 mm); movement: add the
        movement penalty; credit: which Q an agent is paid (rewards.CREDITS); episode_steps:
        episodes of this many steps from a random start frame; fused: observations carry C3;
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
        self.credit, self.fused = credit, fused
        self.rng = np.random.default_rng(seed)
        self.caches = [cache for w in worlds for cache in [_SceneCache(w, fusion.min_confidence, self.cached)] * self.K]
        self.scene_worlds = [w for w in worlds for _ in range(self.K)]    # env b's world
        self.cams = worlds[0].cameras(0)    # intrinsics and normalising scale: the same at every frame
        self.target = worlds[0].target       # the drones' world rewards seeing its target, not everyone
        self.feature_shape = features.feature_shape(tuple(self.dome.resolution[0]))
        self.frames = min(w.frames for w in worlds)

    # --- the episode -------------------------------------------------------------------------------
    def validation_start(self):
        """(B, N) where a validation episode's cameras start."""
        return np.tile(np.arange(self.n), (self.B, 1))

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
        shared = self._collided()
        distance = self._distance_cm(previous)
        reward = shared_reward(self.reward_kind, q, mpjpe)[:, None]
        if self.credit != "team":
            own = reward - self._q_had_stayed(previous)
            reward = own if self.credit == "difference" else reward + own
        reward = reward + COLLISION_PENALTY * shared
        if self.movement:  # on the move asked for (a drone flies only part of it a tick)
            reward = reward + movement_penalty(self.dome.geodesic_cm(previous, viewpoints), self.dome.spacing_cm)
        done = self.t >= self.frames - 1 or (
            self.episode_steps is not None and self.t - self.start >= self.episode_steps)
        info = {"mpjpe_mm": mpjpe, "q": q, "collisions": shared, "distance_cm": distance}
        return self._observation(first=False), reward.astype(np.float32), done, info

    # --- internals ---------------------------------------------------------------------------------
    def _gather(self, name):
        return np.stack([getattr(c, name)[self.t, v] for c, v in zip(self.caches, self.viewpoints)])

    def _views(self):
        """What the cameras see at frame t, (B, N, ...) each: undistorted coords, weights, projection
        matrices and their normalising centres (B, 3), detections, feature maps."""
        return (self._gather("xy"), self._gather("w"), self._gather("P"),
                np.stack([c.center_cm[self.t] for c in self.caches]), self._gather("detections"),
                self._gather("feature"))

    def _collided(self):
        """(B, N) cameras that share a viewpoint."""
        v = self.viewpoints
        return (v[:, :, None] == v[:, None, :]).sum(-1) > 1

    def _distance_cm(self, previous):
        return self.dome.geodesic_cm(previous, self.viewpoints)

    def _capture(self):
        """Capture frame t at the current viewpoints, reconstruct it; Q and MPJPE per env."""
        xy, w, proj, center, self._dets, self._feature = self._views()     # (B, N, P*J, ...)
        vp = self.viewpoints
        Xn = triangulate_normalized(proj, xy, w, self.cams.focal_px[vp], self.fusion)
        X = Xn * self.cams.scale_cm + center[:, None]
        P = self.caches[0].truth.shape[1]
        estimate = self.recon.integrate(X.reshape(self.B, P, J, 3))
        if self.fused:  # what the agents will know of this frame's people when they plan the next
            self._sight = viewpoint_sight(self.dome, estimate)
        truth = np.stack([c.truth[self.t] for c in self.caches])
        valid = np.stack([c.valid[self.t] for c in self.caches])
        if self.target is not None:
            k = slice(self.target, self.target + 1)
            estimate, truth, valid = estimate[:, k], truth[:, k], valid[:, k]
        errors = joint_errors_mm(estimate, truth, valid)
        mpjpe = np.nanmean(errors.reshape(self.B, -1), axis=1)
        return self._q(self._dets), mpjpe

    def _q(self, detections):
        """Q of detections (..., N, P, J, 3): everyone's, or the target's share seen twice."""
        if self.target is None:
            return visibility_reward(detections)
        return visibility_per_person(detections)[0][..., self.target]

    def _q_had_stayed(self, previous):
        """(B, N) Q of this frame had camera i alone stayed at its previous viewpoint."""
        N = previous.shape[1]
        stayed = np.stack([c.detections[self.t, v] for c, v in zip(self.caches, previous)])  # (B, N, P, J, 3)
        each = np.repeat(self._dets[:, None], N, axis=1)                                     # (B, N, N, P, J, 3)
        each[:, np.arange(N), np.arange(N)] = stayed
        return self._q(each)

    def _observation(self, first):
        return observe(self.dome, self.viewpoints, self._dets, self._feature, first,
                       self._sight if self.fused else None)

    def local_bin(self, observer, viewpoint):
        """Bin of `viewpoint` in the local frame of a camera at `observer` (for Consensus)."""
        return self.dome.local_bins()[0][observer, viewpoint]


class FlyingEnv(BatchedEnv):
    """The drones' environment: each env's drones fly (DroneWorld.place, within their limits) towards
    the viewpoints given, and are imaged from where they got to; distance is the path flown and a
    collision a drone nearer than its clearance to a person or another drone."""
    cached = False

    def __init__(self, worlds, n_cameras, **kwargs):
        if kwargs.get("credit", "team") != "team":
            raise InputError("--credit with --world drones: the drones are rewarded as a team (what a drone would "
                             "have seen had it stayed is not imaged)")
        if kwargs.get("fused"):
            raise InputError("--state fused with --world drones: C3 is computed on the studio's fixed dome; the "
                             "drones' virtual dome moves with its target")
        super().__init__(worlds, n_cameras, **kwargs)

    def reset(self, viewpoints=None, start=None):
        """As BatchedEnv's, but the drones start in the follow controller's formation (turned by a
        random azimuth, the same in the K rollouts of a scene), as a rig is launched round its target."""
        if viewpoints is None:
            turns = self.rng.uniform(0, 2 * np.pi, self.B // self.K)
            viewpoints = np.stack([formation(self.dome, self.n, a) for a in turns]).repeat(self.K, axis=0)
        self.flights = [Flight(np.zeros((self.n, 3))) for _ in range(self.B)]
        self._launch = True
        return super().reset(viewpoints, start)

    def validation_start(self):
        return np.tile(formation(self.dome, self.n), (self.B, 1))

    def _views(self):
        out = []
        resolution = tuple(self.dome.resolution[0])
        self._travel, self._hit = np.zeros((self.B, self.n)), np.zeros((self.B, self.n), bool)
        for b, (world, vps, flight) in enumerate(zip(self.scene_worlds, self.viewpoints, self.flights)):
            shot = world.shoot(self.t, vps, None if self._launch else vps, flight)
            dets = shot.observation.detections
            points = dets.reshape(self.n, -1, 3)
            cams = shot.cameras
            out.append((undistort(points[..., :2], cams.K, cams.dist), _weights(points, self.fusion.min_confidence)[0],
                        cams.P, cams.center_cm, dets, features.render(dets, shot.observation.depth_cm, resolution)))
            self._travel[b], self._hit[b] = shot.travel_cm, shot.collisions
        self._launch = False
        xy, w, proj, center, dets, feature = (np.stack(a) for a in zip(*out))
        return xy, w, proj, center, dets.astype(np.float32), feature.astype(features.WIRE_DTYPE)

    def _collided(self):
        return super()._collided() | self._hit

    def _distance_cm(self, previous):
        """The path each drone flew."""
        return self._travel
