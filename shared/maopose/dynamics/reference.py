"""The reference motion a character tracks: a person's estimate with its failed frames filled by
linear interpolation (as the paper does), brought to the control rate, and turned into joint angles
q̂ by inverse kinematics on the character itself."""

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..skeleton import INDEX, J
from ..world.gait import ANKLE_CM
from .character import CONTROL_HZ, to_sim

FEET = [INDEX["l_ankle"], INDEX["r_ankle"]]
PELVIS = [INDEX["body_center"], INDEX["l_hip"], INDEX["r_hip"]]
UP = np.array([0.0, 0.0, 1.0])

# IK weights: the torso's joints anchor the root; the face sites are many and small
JOINT_WEIGHT = np.ones(J)
JOINT_WEIGHT[[0, 2, 3, 6, 9, 12]] = 2.0
JOINT_WEIGHT[[15, 16, 17, 18]] = 0.3
FLAT_FOOT_WEIGHT = 0.5       # m of residual per unit of sole tilt: soles flat (the skeleton has no toes)
SMOOTH_WEIGHT = 0.02         # m per radian of change from the last frame: ill-seen angles hold still
FLOOR_WEIGHT = 20.0          # a sole in the floor, or off it in contact: nearly a constraint
SMOOTH_S = 0.1               # the Gaussian the estimate is smoothed with in time
GAP_SMOOTH_S = 0.3           # ... and where the person was unseen (round_gaps)
MAX_ROOT_SPEED_M_S, MAX_JOINT_SPEED_RAD_S = 4.0, 15.0


def fill_gaps(joints_cm):
    """(T, J, 3) with NaN where unseen -> every joint filled by linear interpolation in time (held
    at the ends), and the (T,) mask of frames where the person was seen at all. A joint never seen
    raises ValueError."""
    x = np.array(joints_cm, float)
    T = len(x)
    flat = x.reshape(T, -1)
    seen = np.isfinite(flat)
    if not seen.any(0).all():
        missing = sorted({int(c) // 3 for c in np.flatnonzero(~seen.any(0))})
        raise ValueError(f"joints {missing} never seen")
    t = np.arange(T)
    # one interpolation per coordinate column (57 of them), not a hot path
    filled = np.stack([np.interp(t, t[seen[:, c]], flat[seen[:, c], c]) for c in range(flat.shape[1])], -1)
    return filled.reshape(x.shape), np.isfinite(x).all(-1).any(-1)


def control_times(frames, fps, hz=CONTROL_HZ):
    """The control steps' times (s) over `frames` samples at fps."""
    return np.arange(0.0, (frames - 1) / fps + 1e-9, 1.0 / hz)


def upsample(joints, fps, hz=CONTROL_HZ):
    """(T, ...) samples at fps -> (times_s, samples at hz) through a cubic spline."""
    out_t = control_times(len(joints), fps, hz)
    return out_t, CubicSpline(np.arange(len(joints)) / fps, joints, axis=0)(out_t)


@dataclass
class Reference:
    times_s: np.ndarray      # (T,) control steps
    qpos: np.ndarray         # (T, nq) q̂: the root's position and quaternion, then the hinge angles
    qvel: np.ndarray         # (T, nv)
    joints_m: np.ndarray     # (T, J, 3) the estimate at the control rate, simulation frame
    fit_m: np.ndarray        # (T, J, 3) what the character reaches of it (its IK)
    contacts: np.ndarray     # (T, 4) estimated contacts at the control rate

    @property
    def frames(self):
        return len(self.times_s)


def _pack(character, x):
    """IK unknowns (root position 3, root rotation vector 3, hinge angles) -> qpos."""
    q = np.zeros(character.nq)
    q[:3] = x[:3]
    q[3:7] = Rotation.from_rotvec(x[3:6]).as_quat(scalar_first=True)
    q[character.hinge_qpos] = x[6:]
    return q


def inverse_kinematics(character, joints_m, contacts=None):
    """q̂ (T, nq) and the joints it reaches (T, J, 3) for targets (T, J, 3) in the simulation frame,
    frame by frame by least squares on the character's own forward kinematics, each frame started
    from the last; soles kept out of the floor, and on it where `contacts` (T, 4) says a foot is."""
    data = mujoco.MjData(character.model)
    model = character.model
    lo, hi = character.hinge_range.T          # radians, as compiled
    n = 6 + len(character.hinges)
    lower = np.concatenate([np.full(6, -np.inf), lo])
    upper = np.concatenate([np.full(6, np.inf), hi])
    feet = model.site_bodyid[character.soles]
    x = np.zeros(n)
    x[:3] = joints_m[0, 2]
    x[3:6] = _heading_rotvec(joints_m[0])
    qs, fits = [], []
    w = np.repeat(JOINT_WEIGHT, 3)
    planted = np.zeros((len(joints_m), 2), bool) if contacts is None else np.asarray(contacts)[:, :2]
    for target, down in zip(joints_m, planted):
        previous = x.copy()

        def residual(v):
            character.fk(data, _pack(character, v))
            tilt = (data.xmat[feet].reshape(-1, 3, 3)[:, :, 2] - UP).ravel()  # the soles' normals off up
            sole = data.site_xpos[character.soles][:, 2]
            floor = np.where(down, sole, np.minimum(sole, 0.0))              # on it if in contact, never in it
            return np.concatenate([w * (data.site_xpos[character.sites] - target).ravel(),
                                   FLAT_FOOT_WEIGHT * tilt, FLOOR_WEIGHT * floor,
                                   SMOOTH_WEIGHT * (v[6:] - previous[6:])])

        x = least_squares(residual, np.clip(x, lower + 1e-6, upper - 1e-6), bounds=(lower, upper),
                          x_scale=1.0, max_nfev=60, xtol=1e-5, ftol=1e-6).x
        q = _pack(character, x)
        qs.append(q)
        fits.append(character.fk(data, q).copy())
    return np.array(qs), np.array(fits)


def _heading_rotvec(joints):
    """The root's rotation for a first guess: facing away from the hips' right-to-left line."""
    left = joints[6] - joints[12]
    yaw = np.arctan2(left[1], left[0]) - np.pi / 2
    return np.array([0.0, 0.0, yaw])


def velocities(character, qpos, hz=CONTROL_HZ):
    """qvel (T, nv) by finite differences of qpos on the character's joint space."""
    qvel = np.zeros((len(qpos), character.model.nv))
    for t in range(len(qpos) - 1):
        mujoco.mj_differentiatePos(character.model, qvel[t], 1.0 / hz, qpos[t], qpos[t + 1])
    if len(qpos) > 1:
        qvel[-1] = qvel[-2]
    # what a body can do: a reference faster than this is noise, and servos chasing it blow up
    qvel[:, :3] = np.clip(qvel[:, :3], -MAX_ROOT_SPEED_M_S, MAX_ROOT_SPEED_M_S)
    qvel[:, 3:] = np.clip(qvel[:, 3:], -MAX_JOINT_SPEED_RAD_S, MAX_JOINT_SPEED_RAD_S)
    return qvel


def plant_feet(joints_cm, contacts):
    """Each foot held still on the floor through each run of frames its contact is estimated in:
    the ankle at the run's median floor position, at the height a flat foot puts it. A body whose
    feet stand cannot follow an estimate whose feet wander by its noise. (T, J, 3) cm, Panoptic."""
    x = np.array(joints_cm, float)
    for k, joint in enumerate(FEET):
        down = np.asarray(contacts)[:, k]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], down.astype(int), [0]])))
        for start, end in zip(edges[::2], edges[1::2]):          # the runs in contact, a few per clip
            x[start:end, joint, [0, 2]] = np.median(x[start:end, joint][:, [0, 2]], axis=0)
            x[start:end, joint, 1] = -ANKLE_CM
    return x


def plant_pelvis(joints_cm, seated):
    """The pelvis and hips held still through each run of `seated` (T,) frames, at the run's median:
    a seated body cannot follow an estimate whose pelvis wanders on the seat by its noise (the seat
    holds it, and a pull after the noise only fights the seat's friction). (T, J, 3) cm."""
    x = np.array(joints_cm, float)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(seated).astype(int), [0]])))
    for start, end in zip(edges[::2], edges[1::2]):
        x[start:end, PELVIS] = np.median(x[start:end, PELVIS], axis=0)
    return x


def round_gaps(joints_cm, unseen, fps, smooth_s=GAP_SMOOTH_S):
    """(T, J, 3) filled joints with the frames `unseen` (T,) blended, over a frame, into the
    sequence smoothed by a Gaussian of smooth_s: the linear interpolation's sudden changes of speed
    at a gap's ends rounded off, the seen frames away from it untouched."""
    x = np.asarray(joints_cm, float)
    if not np.any(unseen):
        return x
    share = gaussian_filter1d(np.asarray(unseen, float), 1.0)[:, None, None]
    return (1.0 - share) * x + share * gaussian_filter1d(x, smooth_s * fps, axis=0, mode="nearest")


def make_reference(character, joints_cm, contacts, fps, smooth_s=SMOOTH_S, seated=None, unseen=None):
    """The Reference of one person's filled (T, J, 3) cm estimate at fps, with its (T, 4) contacts:
    smoothed in time (a Gaussian of smooth_s), so that a servo is not asked to follow the
    estimate's frame-to-frame noise, its feet planted where they are in contact and its pelvis
    where it is `seated` (T,), then brought to the control rate. Through the frames the person was
    `unseen` (T,) the interpolation's kinks at the gap's ends are rounded off (round_gaps): a body
    chasing a sudden change of speed there swings its upper body after it (on two walkers, the gap
    0.95 -> 0.86 and 1.12 -> 1.05 × interpolation)."""
    x = np.asarray(joints_cm, float) if unseen is None else round_gaps(joints_cm, unseen, fps)
    smooth = gaussian_filter1d(x, smooth_s * fps, axis=0, mode="nearest")
    if seated is not None:
        smooth = plant_pelvis(smooth, seated)
    times, joints = upsample(to_sim(plant_feet(smooth, contacts)), fps)
    step = np.clip(np.round(times * fps).astype(int), 0, len(contacts) - 1)
    contacts = np.asarray(contacts)[step]
    qpos, fit = inverse_kinematics(character, joints, contacts)
    return Reference(times, qpos, velocities(character, qpos), joints, fit, contacts)
