"""A physics character for one person: a MuJoCo humanoid built on the coco19 skeleton, its bones the
lengths measured from that person's estimate, segment masses from anthropometric tables, every joint
driven by a PD servo.

MuJoCo works in metres, kilograms and seconds with z up; the world is Panoptic (cm, y down). `to_sim`
and `from_sim` convert. Each coco19 joint is a site on the body that carries it, so forward kinematics
reads the character back as a coco19 skeleton.
"""

import re
from dataclasses import dataclass

import mujoco
import numpy as np

from ..skeleton import INDEX, J
from ..world.gait import ANKLE_CM
from ..world.people import body_sizes_cm

# Segment mass fractions of body mass, limbs per side (de Leva 1996, adjusting Zatsiorsky-Seluyanov; men).
MASS_FRACTION = {"head": 0.0694, "trunk": 0.4346, "upper_arm": 0.0271, "forearm": 0.0162, "hand": 0.0061,
                 "thigh": 0.1416, "shank": 0.0433, "foot": 0.0137}
BMI = 23.0                      # body mass from height, kg/m²
BONE_QUANTILE = 0.4              # of a bone's lengths over the frames (Bones.measure)
CONTROL_HZ = 30.0
SUBSTEPS = 16                   # physics steps per control step (2.1 ms each)
FOOT_LENGTH_M, FOOT_WIDTH_M, SOLE_M = 0.24, 0.09, 0.03
# PD servo stiffness (N·m/rad) per joint group for a 70 kg body, scaled by mass; damping kp · DAMPING_S
DAMPING_S = 0.1
STIFFNESS = {"hip": 600.0, "knee": 500.0, "ankle": 400.0, "spine": 700.0, "neck": 100.0, "shoulder": 150.0,
             "elbow": 80.0}
PELVIS_RADIUS_M = 0.09
SEAT_HALF_M = 0.20              # a seat's half width and depth
SEAT_BOX_HALF_M = 0.5           # the seat's box: tall enough to reach under the floor from any seat
TORQUE_LIMIT = {"hip": 300.0, "knee": 300.0, "ankle": 200.0, "spine": 300.0, "neck": 50.0, "shoulder": 100.0,
                "elbow": 60.0}


def to_sim(x_cm):
    """Panoptic cm (y down) -> MuJoCo m (z up): (x, y, z) -> (x, z, -y) / 100, a proper rotation."""
    x = np.asarray(x_cm, float) / 100.0
    return np.stack([x[..., 0], x[..., 2], -x[..., 1]], -1)


def from_sim(x_m):
    x = np.asarray(x_m, float) * 100.0
    return np.stack([x[..., 0], -x[..., 2], x[..., 1]], -1)


@dataclass
class Bones:
    """One person's bone lengths (m), medians over the frames where both ends were seen."""
    hip_half: float
    thigh: float
    shin: float
    torso: float            # body_center to neck
    shoulder_half: float
    shoulder_drop: float    # neck down to the shoulders' line
    upper_arm: float
    forearm: float
    head: dict              # nose, eyes, ears: offsets from the neck in the head's frame (m)

    @property
    def height_m(self):
        return ANKLE_CM / 100.0 + self.thigh + self.shin + self.torso + 0.25

    @property
    def mass_kg(self):
        return BMI * self.height_m ** 2

    @classmethod
    def measure(cls, joints_cm):
        """Bones of a (T, J, 3) sequence in cm (NaN where unseen): the proportions of the real people
        in data/ (adults' segment ratios vary by a few percent), scaled by one factor read from every
        bone at once. A bone measured on its own is as long as its ends' errors make it: noise
        lengthens a bone more often than it shortens it, and an estimate whose ankles wander put the
        shins of one person 40 % long, a leg that no reference can be tracked with. The factor is the
        median over bones of each one's 40th percentile over the frames (the median of lengths runs
        1-13 % long on the system's own estimates, the 40th percentile within 5 %)."""
        x = to_sim(joints_cm)
        template = body_sizes_cm()

        def lengths(a, b):
            d = np.linalg.norm(x[:, INDEX[a]] - x[:, INDEX[b]], axis=-1)
            d = d[np.isfinite(d)]
            if not len(d):
                raise ValueError(f"no frame with both {a} and {b}")
            return d

        def both(a, b):
            return np.concatenate([lengths("l_" + a, "l_" + b), lengths("r_" + a, "r_" + b)])

        measured = {"hip_half": 0.5 * lengths("l_hip", "r_hip"), "thigh": both("hip", "knee"),
                    "shin": both("knee", "ankle"), "torso": lengths("neck", "body_center"),
                    "shoulder_half": 0.5 * lengths("l_shoulder", "r_shoulder"),
                    "upper_arm": both("shoulder", "elbow"), "forearm": both("elbow", "wrist")}
        scale = float(np.median([np.quantile(d, BONE_QUANTILE) / (template[k] / 100.0) for k, d in measured.items()]))
        neck = x[:, INDEX["neck"]]
        shoulders = 0.5 * (x[:, INDEX["l_shoulder"]] + x[:, INDEX["r_shoulder"]])
        drop = np.linalg.norm(shoulders - neck, axis=-1)
        head = {}
        # the face in a frame at the neck: up along the neck->nose line's vertical, forward horizontal
        for name in ("nose", "l_eye", "r_eye", "l_ear", "r_ear"):
            head[name] = np.nanmedian(_in_body_frame(x, x[:, INDEX[name]] - neck), axis=0)
        return cls(**{k: scale * template[k] / 100.0 for k in measured}, shoulder_drop=float(np.nanmedian(drop)),
                   head=head)


def _in_body_frame(x, v):
    """v (T, 3) expressed in each frame's body frame: x forward, y left, z up (from the hips)."""
    left = x[:, INDEX["l_hip"]] - x[:, INDEX["r_hip"]]
    left[:, 2] = 0
    left /= np.linalg.norm(left, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    forward = np.cross(left, up)
    return np.stack([(v * forward).sum(-1), (v * left).sum(-1), v[:, 2]], -1)


# Each ball joint as three hinges about the body's x (forward: abduction, + to the left), y (left:
# flexion, + turns a limb hanging down backwards) and z (up: twist) axes, so that each takes its own
# servo and q is a vector of angles. Ranges (degrees) are a body's (Kapandji; hip flexion 120°,
# extension 30°, abduction 45°, twist ±45°, ...): without them inverse kinematics on a noisy
# estimate twists hips half a turn to reach a knee. Left side; the right mirrors x and z.
RANGES_DEG = {"hip": ((-30, 45), (-120, 30), (-45, 45)), "ankle": ((-30, 30), (-45, 45)),
              "spine": ((-30, 30), (-30, 60), (-40, 40)), "neck": ((-45, 45), (-45, 60), (-80, 80)),
              "shoulder": ((-30, 170), (-180, 60), (-90, 90))}


def _joint(name, group, side="l"):
    out = []
    for (axis, vector), (lo, hi) in zip((("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")), RANGES_DEG[group]):
        if side == "r" and axis != "y":
            lo, hi = -hi, -lo
        out.append(f'<joint name="{name}_{axis}" type="hinge" axis="{vector}" range="{lo} {hi}" class="{group}"/>')
    return "".join(out)


def build_xml(bones, seat=False):
    """MJCF of the character standing in its rest pose (feet flat, arms down), pelvis at the origin's
    standing height; with `seat`, a box on the floor (the scene object, placed by Character.place_seat)."""
    b, m = bones, bones.mass_kg
    mass = {k: f * m for k, f in MASS_FRACTION.items()}
    hip_z = ANKLE_CM / 100.0 + b.thigh + b.shin
    s = ['<mujoco model="maopose-character">',
         f'<option timestep="{1.0 / CONTROL_HZ / SUBSTEPS:.6f}" iterations="20" integrator="implicitfast"/>',
         # the body's geoms touch the floor but not one another (legs that brush when they pass,
         # arms that hang against the flanks), as the skeleton's capsules are only roughly the body
         '<default><geom condim="3" friction="1.0 0.02 0.01" solref="0.01 1" contype="1" conaffinity="2"/>']
    scale = m / 70.0
    for group, kp in STIFFNESS.items():
        s.append(f'<default class="{group}"><joint armature="0.02"/>'
                 f'<position kp="{kp * scale:.3f}" kv="{kp * scale * DAMPING_S:.3f}" forcelimited="true" '
                 f'forcerange="-{TORQUE_LIMIT[group] * scale:.1f} {TORQUE_LIMIT[group] * scale:.1f}"/></default>')
    s.append('</default><worldbody><geom name="floor" type="plane" size="20 20 0.1" contype="2" conaffinity="1"/>')
    if seat:  # a mocap body, placed per MjData (parked under the floor until then); touched as the floor is
        s.append(f'<body name="seat" mocap="true" pos="0 0 -5"><geom name="seat" type="box" '
                 f'size="{SEAT_HALF_M} {SEAT_HALF_M} {SEAT_BOX_HALF_M}" contype="2" conaffinity="1" '
                 'rgba="0.47 0.32 0.2 1"/></body>')
    s.append(f'<body name="pelvis" pos="0 0 {hip_z:.4f}"><freejoint name="root"/>'
             f'<geom name="pelvis" type="capsule" fromto="0 {b.hip_half:.4f} 0 0 -{b.hip_half:.4f} 0" '
             f'size="{PELVIS_RADIUS_M}" mass="{0.25 * mass["trunk"]:.3f}"/><site name="body_center"/>')
    for side, sign in (("l", 1), ("r", -1)):
        y = sign * b.hip_half
        s.append(f'<body name="{side}_thigh" pos="0 {y:.4f} 0">{_joint(side + "_hip", "hip", side)}'
                 f'<site name="{side}_hip"/>'
                 f'<geom type="capsule" fromto="0 0 0 0 0 -{b.thigh:.4f}" size="0.07" mass="{mass["thigh"]:.3f}"/>'
                 f'<body name="{side}_shin" pos="0 0 -{b.thigh:.4f}">'
                 f'<joint name="{side}_knee" type="hinge" axis="0 1 0" range="0 150" class="knee"/>'
                 f'<site name="{side}_knee"/>'
                 f'<geom type="capsule" fromto="0 0 0 0 0 -{b.shin:.4f}" size="0.05" mass="{mass["shank"]:.3f}"/>'
                 f'<body name="{side}_foot" pos="0 0 -{b.shin:.4f}">'
                 f'{_joint(side + "_ankle", "ankle", side)}<site name="{side}_ankle"/>'
                 f'<geom name="{side}_foot" type="box" pos="0.05 0 {-(ANKLE_CM / 100.0) + SOLE_M / 2:.4f}" '
                 f'size="{FOOT_LENGTH_M / 2} {FOOT_WIDTH_M / 2} {SOLE_M / 2}" mass="{mass["foot"]:.3f}"/>'
                 f'<site name="{side}_sole" pos="0.05 0 {-(ANKLE_CM / 100.0):.4f}"/>'
                 '</body></body></body>')
    s.append(f'<body name="torso" pos="0 0 0">{_joint("spine", "spine")}'
             f'<geom type="capsule" fromto="0 0 0.08 0 0 {b.torso - 0.08:.4f}" size="0.13" '
             f'mass="{0.75 * mass["trunk"]:.3f}"/>'
             f'<body name="neck" pos="0 0 {b.torso:.4f}"><site name="neck"/>')
    s.append(f'<body name="head" pos="0 0 0">{_joint("neck", "neck")}'
             f'<geom type="sphere" pos="{0.3 * b.head["nose"][0]:.4f} 0 {b.head["nose"][2]:.4f}" size="0.09" '
             f'mass="{mass["head"]:.3f}"/>'
             + "".join(f'<site name="{n}" pos="{v[0]:.4f} {v[1]:.4f} {v[2]:.4f}"/>' for n, v in b.head.items())
             + '</body>')
    for side, sign in (("l", 1), ("r", -1)):
        s.append(f'<body name="{side}_upper_arm" pos="0 {sign * b.shoulder_half:.4f} -{b.shoulder_drop:.4f}">'
                 f'{_joint(side + "_shoulder", "shoulder", side)}<site name="{side}_shoulder"/>'
                 f'<geom type="capsule" fromto="0 0 0 0 0 -{b.upper_arm:.4f}" size="0.045" '
                 f'mass="{mass["upper_arm"]:.3f}"/>'
                 f'<body name="{side}_forearm" pos="0 0 -{b.upper_arm:.4f}">'
                 f'<joint name="{side}_elbow" type="hinge" axis="0 1 0" range="-150 0" class="elbow"/>'
                 f'<site name="{side}_elbow"/>'
                 f'<geom type="capsule" fromto="0 0 0 0 0 -{b.forearm:.4f}" size="0.035" '
                 f'mass="{mass["forearm"] + mass["hand"]:.3f}"/>'
                 f'<site name="{side}_wrist" pos="0 0 -{b.forearm:.4f}"/></body></body>')
    s.append('</body></body></body></worldbody><actuator>')
    xml = "".join(s)
    # one PD servo per hinge, in the hinge's class (its gains and torque limit); MuJoCo integrates its
    # damping implicitly (implicitfast), which stiff servos on light links need to stay stable
    for name, group in hinge_groups(xml):
        s.append(f'<position name="{name}" joint="{name}" class="{group}"/>')
    s.append("</actuator></mujoco>")
    return "".join(s)


def hinge_groups(xml):
    """[(hinge name, servo group)] in the model's order."""
    return re.findall(r'<joint name="(\w+)" type="hinge" [^>]*class="(\w+)"', xml)


class Character:
    """The compiled model and what reading it needs: hinge joints and their servos, the coco19 sites,
    the feet's soles."""

    def __init__(self, bones, seat=False):
        self.bones = bones
        xml = build_xml(bones, seat)
        self.model = mujoco.MjModel.from_xml_string(xml)
        scale = bones.mass_kg / 70.0
        self.torque_limit = np.array([TORQUE_LIMIT[group] * scale for _, group in hinge_groups(xml)])
        m = self.model
        self.hinges = np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
        self.hinge_qpos = m.jnt_qposadr[self.hinges]          # where each hinge's angle sits in qpos
        self.hinge_dof = m.jnt_dofadr[self.hinges]
        self.hinge_range = m.jnt_range[self.hinges].copy()
        self.sites = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in _JOINT_NAMES])
        self.soles = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in ("l_sole", "r_sole")])
        self.feet = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("l_foot", "r_foot")])
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
        self.head = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "head")
        self.nq, self.nu = m.nq, m.nu
        # every body but the world and the seat
        self.links = np.array([b for b in range(1, m.nbody) if m.body_mocapid[b] < 0])

    def place_seat(self, seat, data):
        """Put the box of MjData `data` where `seat` (dynamics.scene.Seat) says: a mocap body's pose,
        its top at the seat's height and the rest of it under the floor (a static box touches nothing
        static), so that every character of a batch may sit on a seat of its own."""
        data.mocap_pos[0] = [seat.centre_xy_m[0], seat.centre_xy_m[1], seat.height_m - SEAT_BOX_HALF_M]
        data.mocap_quat[0] = [np.cos(seat.yaw / 2.0), 0.0, 0.0, np.sin(seat.yaw / 2.0)]

    @staticmethod
    def servo_targets(target, target_velocity):
        """The position servos' controls for PD towards `target` angles moving at `target_velocity`:
        kp (q̄ + kv/kp q̂' − q) − kv q' = kp (q̄ − q) + kv (q̂' − q'), damping relative to the reference."""
        return target + DAMPING_S * target_velocity

    def joints_m(self, data):
        """The coco19 joints (J, 3) of `data` after kinematics, in the simulation frame."""
        return data.site_xpos[self.sites].copy()

    def fk(self, data, qpos):
        data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, data)
        return data.site_xpos[self.sites]


_JOINT_NAMES = tuple(n for n in
                     ("neck", "nose", "body_center", "l_shoulder", "l_elbow", "l_wrist", "l_hip", "l_knee",
                      "l_ankle", "r_shoulder", "r_elbow", "r_wrist", "r_hip", "r_knee", "r_ankle", "l_eye",
                      "l_ear", "r_eye", "r_ear"))
assert len(_JOINT_NAMES) == J
