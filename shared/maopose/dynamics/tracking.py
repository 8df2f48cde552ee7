"""Tracking a reference in physics: the character's state s = [φ, p, R, v, ω], the PD target
q̄ = q̂ + a, the tracking reward r_track of the paper, early termination when it falls. A batch of
characters steps together (one MjData each) so that a policy's forward pass serves them all."""

import mujoco
import numpy as np

from . import scene
from .character import PELVIS_RADIUS_M, SUBSTEPS

ACTION_SCALE_RAD = 0.3
# r_track = Σ w · exp(-α · error²), the paper's terms
WEIGHTS = {"q": 0.5, "v": 0.1, "ori": 0.15, "contact": 0.15, "reg": 0.1}
ALPHA = {"q": 2.0, "v": 0.02, "ori": 10.0, "contact": 0.5, "reg": 0.5}
ROOT_WEIGHT = 10.0         # the root's position error (m) counts this much in ‖q̂ − q‖ (radians)
FALL_DROP = 0.5            # fallen: the head below this share of its reference height ...
FALL_DRIFT_M = 0.5         # ... or the pelvis this far from its reference
CONTACT_M = 0.01           # a sole or hand this near the floor touches it
# the root assist's gains per kg of body: 60 N/m per kg pulls a 62 kg body with 186 N at 5 cm; the
# turning gain holds a walker upright (at 5 N·m/rad per kg one tipped 30-60° and hung in the assist,
# feet off the floor: 1.3-1.9 × the estimate's MPJPE; at 20, 0.8-1.1); more damping than 0.5 N·m·s/rad
# per kg, applied outside the integrator, makes the pelvis's small inertia blow up
ASSIST_KP, ASSIST_KD, ASSIST_KP_ROT, ASSIST_KD_ROT = 60.0, 12.0, 20.0, 0.5
REST_HEIGHT_M = np.array([0.0, 0.0, 0.035, 0.035])   # soles, and wrists at their forearm's radius


def up_angle(head, pelvis):
    """The angle (rad) of the pelvis->head vector to the up axis, (..., 3) positions."""
    d = head - pelvis
    return np.arctan2(np.linalg.norm(d[..., :2], axis=-1), d[..., 2])


class Tracker:
    """n characters tracking `reference` within the window [start, end) of its control steps; with
    `seat` (dynamics.scene.Seat, the character built with one), on it where the reference sits."""

    def __init__(self, character, reference, start, end, n=1, seat=None):
        self.c, self.ref, self.start, self.end = character, reference, start, end
        self.data = [mujoco.MjData(character.model) for _ in range(n)]
        self.t = np.full(n, start)
        self.ref_up = up_angle(reference.joints_m[:, 1], reference.joints_m[:, 2])
        self.ref_head_z = reference.joints_m[:, 1, 2]
        hands = [mujoco.mj_name2id(character.model, mujoco.mjtObj.mjOBJ_SITE, s) for s in ("l_wrist", "r_wrist")]
        self.effectors = np.concatenate([character.soles, hands])       # END_EFFECTORS order
        self.torque_limit = character.torque_limit
        self.assist_n = np.zeros((n, 6))      # the root assist of each character's last step (N, N·m)
        self.seats = [None] * n                  # each character's seat
        self.seat_frames = np.zeros(reference.frames, bool)
        if seat is not None:
            self.seat_frames = scene.in_use(seat, reference.joints_m[:, 2])
            for i in range(n):
                self.use_seat(i, seat)

    def use_seat(self, i, seat):
        """Character i's seat, in the physics, in the state and in the reward from now on."""
        self.seats[i] = seat
        self.c.place_seat(seat, self.data[i])

    @property
    def obs_size(self):
        return len(self.observe(0))

    def reset(self, i, t, qpos=None, qvel=None):
        """Character i at control step t: in the reference's state, or the one given."""
        d = self.data[i]
        mujoco.mj_resetData(self.c.model, d)
        if self.seats[i] is not None:     # a reset parks the seat's mocap body again
            self.c.place_seat(self.seats[i], d)
        d.qpos[:] = self.ref.qpos[t] if qpos is None else qpos
        d.qvel[:] = self.ref.qvel[t] if qvel is None else qvel
        mujoco.mj_forward(self.c.model, d)
        self.t[i] = t
        return self.observe(i)

    def observe(self, i):
        """The state and the scene: state(i), then the seat as scene.features gives it."""
        return np.concatenate([self.state(i), scene.features(self.seats[i], self.data[i].xpos[self.c.pelvis])])

    def state(self, i):
        """[φ, p, R, v, ω] with positions relative to the pelvis, and the next reference angles
        relative to the character's (so that one network can be carried from window to window)."""
        d, c = self.data[i], self.c
        phase = (self.t[i] - self.start) / max(1, self.end - self.start)
        pelvis = d.xpos[c.pelvis]
        p = (d.xpos[c.links] - pelvis).ravel()
        R = d.xquat[c.links].ravel()
        v = d.cvel[c.links][:, 3:].ravel()
        w = d.cvel[c.links][:, :3].ravel()
        nxt = self.ref.qpos[min(self.t[i] + 1, self.ref.frames - 1)]
        ahead = nxt[c.hinge_qpos] - d.qpos[c.hinge_qpos]
        return np.concatenate([[phase, pelvis[2]], p, R, 0.1 * v, 0.1 * w, ahead]).astype(np.float32)

    def step(self, i, action):
        """Apply q̄ = q̂(t+1) + a for one control step. Returns (obs, reward, done, fell, terms)."""
        d, c, model = self.data[i], self.c, self.c.model
        t = min(self.t[i] + 1, self.ref.frames - 1)
        target = self.ref.qpos[t][c.hinge_qpos] + ACTION_SCALE_RAD * np.clip(action, -1.0, 1.0)
        target = np.clip(target, c.hinge_range[:, 0], c.hinge_range[:, 1])
        velocity = self.ref.qvel[t][c.hinge_dof]
        assist = np.zeros(6)
        d.ctrl[:] = c.servo_targets(target, velocity)
        for _ in range(SUBSTEPS):
            assist += self.assist(i, t) / SUBSTEPS
            mujoco.mj_step(model, d)
        self.assist_n[i] = assist
        self.t[i] = t
        terms = self.reward_terms(i, t)
        reward = sum(WEIGHTS[k] * terms[k] for k in WEIGHTS)
        if self.seat_frames[t] and self.seats[i] is not None:   # r = (1 - share) r_track + share r_scene
            pelvis = d.xpos[c.pelvis]
            r_scene, scene_terms = scene.reward(self.seats[i], pelvis, d.xmat[c.pelvis].reshape(3, 3)[:2, 0],
                                                d.subtree_com[c.pelvis])
            reward = (1.0 - scene.SCENE_SHARE) * reward + scene.SCENE_SHARE * r_scene
            terms.update({f"scene_{k}": v for k, v in scene_terms.items()}, scene=r_scene)
        fell = self.fallen(i, t)
        done = fell or t >= self.end - 1
        return self.observe(i), (0.0 if fell else reward), done, fell, terms

    def assist(self, i, t):
        """The root's residual wrench (RFC, Yuan & Kitani 2020): a PD pull of the pelvis towards its
        reference position and orientation, applied as an external force, so that a short window's
        policy need not learn balance from nothing; its size is reported, never hidden. On a seat it
        never pulls the pelvis lower than resting on it: an estimate's pelvis dips into the seat by
        its noise, and a pull after it only pressed the body into the box."""
        d, c, q_hat, v_hat = self.data[i], self.c, self.ref.qpos[t], self.ref.qvel[t]
        m = self.c.bones.mass_kg
        goal = q_hat[:3]
        if self.seat_frames[t] and self.seats[i] is not None:
            goal = np.array([goal[0], goal[1], max(goal[2], self.seats[i].height_m + PELVIS_RADIUS_M)])
        force = ASSIST_KP * m * (goal - d.qpos[:3]) + ASSIST_KD * m * (v_hat[:3] - d.qvel[:3])
        error = np.zeros(3)
        mujoco.mju_subQuat(error, q_hat[3:7], d.qpos[3:7])      # body frame, as the free joint's ω
        torque = ASSIST_KP_ROT * m * error + ASSIST_KD_ROT * m * (v_hat[3:6] - d.qvel[3:6])
        torque = d.xmat[c.pelvis].reshape(3, 3) @ torque        # xfrc_applied takes world axes
        wrench = np.concatenate([force, torque])
        d.xfrc_applied[c.pelvis] = wrench
        return wrench

    def reward_terms(self, i, t):
        d, c, ref = self.data[i], self.c, self.ref
        q, q_hat = d.qpos, ref.qpos[t]
        dq = q[c.hinge_qpos] - q_hat[c.hinge_qpos]
        root = ROOT_WEIGHT * np.linalg.norm(q[:3] - q_hat[:3])
        e_q = float(dq @ dq + root * root)
        dv = d.qvel[c.hinge_dof] - ref.qvel[t][c.hinge_dof]
        e_ori = float(up_angle(d.site_xpos[c.sites[1]], d.site_xpos[c.sites[2]]) - self.ref_up[t])
        e_contact = float(np.sum(self.contacts(i) != ref.contacts[t]))
        tau = d.actuator_force / self.torque_limit
        return {"q": np.exp(-ALPHA["q"] * e_q), "v": np.exp(-ALPHA["v"] * float(dv @ dv)),
                "ori": np.exp(-ALPHA["ori"] * e_ori ** 2), "contact": np.exp(-ALPHA["contact"] * e_contact),
                "reg": np.exp(-ALPHA["reg"] * float(tau @ tau) / len(tau))}

    def fallen(self, i, t):
        d, c = self.data[i], self.c
        head = d.site_xpos[c.sites[1]][2]
        drift = np.linalg.norm(d.xpos[c.pelvis][:2] - self.ref.qpos[t][:2])
        return bool(head < FALL_DROP * self.ref_head_z[t] or drift > FALL_DRIFT_M)

    def contacts(self, i):
        """Which END_EFFECTORS of character i touch the floor now."""
        d = self.data[i]
        return d.site_xpos[self.effectors][:, 2] < CONTACT_M + REST_HEIGHT_M
