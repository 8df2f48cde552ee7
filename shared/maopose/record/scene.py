"""What Foxglove draws of a session, built from the bus messages: skeletons (estimate and truth),
camera poses and frusta, the dome's candidate viewpoints and each camera's 2D keypoints.

Foxglove works in metres with any frame tree; the dome's frame (cm, Panoptic's y down) hangs under
a z-up `world` frame so that the 3D panel opens the right way up. The SDK's message classes take one
object per point, so drawing loops over points: it runs once per message in the recorder, never in
the pipeline.
"""

import colorsys

import numpy as np
from foxglove import messages as fg
from scipy.spatial.transform import Rotation

from ..plumbing.schema import joints_from_wire
from ..skeleton import BONES

WORLD, DOME = "world", "dome"
FRUSTUM_DEPTH_M = 0.4
CM = 0.01  # metres per cm

# Topics of the drawn channels (the raw bus messages keep their key expressions as topics).
TOPIC_DOME, TOPIC_TF, TOPIC_CAMERAS = "/dome", "/tf", "/cameras"
TOPIC_POSE3D, TOPIC_TRUTH, TOPIC_STATS = "/pose3d", "/truth", "/stats"
TOPIC_REFINED = "/refined"      # maopose refine's physically plausible skeleton (dynamics/output.py)


def drawn_topics(cameras):
    """Every drawn topic of a run with `cameras` cameras and its message type (not /stats, JSON):
    a live view declares them all before the first tick, so a viewer can subscribe at once."""
    per_camera = [(topic(c), kind) for c in range(cameras)
                  for topic, kind in ((keypoints_topic, fg.ImageAnnotations), (calibration_topic, fg.CameraCalibration))]
    return [(TOPIC_TF, fg.FrameTransform), (TOPIC_DOME, fg.SceneUpdate), (TOPIC_CAMERAS, fg.SceneUpdate),
            (TOPIC_POSE3D, fg.SceneUpdate), (TOPIC_TRUTH, fg.SceneUpdate)] + per_camera


def camera_frame(camera):
    return f"camera_{camera}"


def keypoints_topic(camera):
    return f"/camera_{camera}/keypoints"


def calibration_topic(camera):
    return f"/camera_{camera}/calibration"


def image_topic(camera):
    return f"/camera_{camera}/image"


def timestamp(ns):
    return fg.Timestamp(sec=int(ns) // 1_000_000_000, nsec=int(ns) % 1_000_000_000)


def _vec(p):
    return fg.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _point(p):
    return fg.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quat(rotation):
    x, y, z, w = rotation.as_quat()
    return fg.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _color(rgba):
    return fg.Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def person_color(ident, alpha=1.0):
    """A stable, distinct colour per identity (golden-ratio hues)."""
    r, g, b = colorsys.hsv_to_rgb((ident * 0.618034) % 1.0, 0.75, 0.95)
    return (r, g, b, alpha)


IDENTITY = fg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
TRUTH_COLOR = (0.6, 0.6, 0.6, 0.5)
DOME_COLOR = (0.55, 0.6, 0.7, 0.8)
CAMERA_COLOR = (1.0, 0.85, 0.2, 1.0)
TARGET_COLOR = (1.0, 0.3, 0.3, 1.0)
CHAIR_COLOR = (0.47, 0.32, 0.2, 0.8)


class SceneDrawer:
    """Foxglove messages for one dome: each method takes decoded bus fields and returns
    [(topic, message)]."""

    def __init__(self, dome):
        self.dome = dome
        # the dome's frame in a z-up world: its `up` becomes +z
        self.dome_in_world, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [dome.up])
        self.camera_in_dome = Rotation.from_matrix(np.transpose(dome.R, (0, 2, 1)))  # camera -> dome axes
        # Each /cameras update carries every camera's latest frustum: a player that seeks shows a
        # topic's last message only, and one camera per message would leave the others undrawn.
        self.frusta = {}
        self.image_scale = {}  # camera -> (sx, sy) from its calibration's pixels to its image's
        self.moving = False    # the drones' world: the viewpoints are drawn where each tick has them
        self.chairs = None     # world.chairs.Boxes of the scene, drawn with the viewpoints

    def dome_frame(self, ns):
        return fg.FrameTransform(timestamp=timestamp(ns), parent_frame_id=WORLD, child_frame_id=DOME,
                                 translation=fg.Vector3(x=0.0, y=0.0, z=0.0), rotation=_quat(self.dome_in_world))

    def viewpoints(self, ns, active=(), centre_cm=None):
        """Every candidate viewpoint as a small sphere; those in use are drawn larger. `centre_cm`:
        the drones' virtual dome, drawn round where it is this tick (its target marked)."""
        active = set(int(v) for v in active)
        positions = self.viewpoint_positions(centre_cm)
        spheres = [fg.SpherePrimitive(pose=fg.Pose(position=_vec(p * CM), orientation=IDENTITY),
                                      size=_vec([0.12 if v in active else 0.06] * 3), color=_color(DOME_COLOR))
                   for v, p in enumerate(positions)]
        texts = [] if centre_cm is None else [fg.TextPrimitive(
            pose=fg.Pose(position=_vec(centre_cm * CM), orientation=IDENTITY), billboard=True, font_size=14.0,
            scale_invariant=True, color=_color(TARGET_COLOR), text="target")]
        entity = fg.SceneEntity(timestamp=timestamp(ns), frame_id=DOME, id="viewpoints", spheres=spheres, texts=texts)
        entities = [entity] + ([self.boxes(ns, "chairs", self.chairs)] if self.chairs is not None else [])
        return [(TOPIC_TF, self.dome_frame(ns)), (TOPIC_DOME, fg.SceneUpdate(entities=entities))]

    def boxes(self, ns, name, boxes, color=CHAIR_COLOR):
        """world.chairs.Boxes as one entity of cubes."""
        cubes = []
        for centre, half, left, forward in zip(boxes.centre_cm, boxes.half_cm, boxes.left(), boxes.forward()):
            # the cube's axes: left, down (the dome's y) and backward, a right-handed frame
            turn = Rotation.from_matrix(np.stack([left, [0.0, 1.0, 0.0], -forward], 1))
            cubes.append(fg.CubePrimitive(pose=fg.Pose(position=_vec(centre * CM), orientation=_quat(turn)),
                                          size=_vec(2 * half * CM), color=_color(color)))
        return fg.SceneEntity(timestamp=timestamp(ns), frame_id=DOME, id=name, cubes=cubes)

    def viewpoint_positions(self, centre_cm=None):
        """(V, 3) cm: the dome's viewpoints, or the drones' virtual dome placed round `centre_cm`."""
        return self.dome.positions if centre_cm is None else self.dome.positions - self.dome.center + centre_cm

    def camera_place(self, frame):
        """Where a frame's camera was (cm) and its camera -> dome rotation: its viewpoint's, or where
        a drone flew (the frame's `camera_pose`)."""
        if frame.get("camera_pose") is None:
            return self.dome.positions[frame["viewpoint"]], self.camera_in_dome[frame["viewpoint"]]
        R, t = frame["camera_pose"][:, :3], frame["camera_pose"][:, 3]
        return -R.T @ t, Rotation.from_matrix(R.T)

    def drones(self, m):
        """A `drones` message: the virtual dome where it is this tick, round its target."""
        self.moving = True
        return self.viewpoints(m["capture_ns"], centre_cm=m["centre_cm"])

    def camera(self, frame):
        """A `frame` message -> the camera's pose, the frusta of every camera so far and its calibration."""
        cam, vp, ns = frame["camera"], frame["viewpoint"], frame["capture_ns"]
        child = camera_frame(cam)
        at, looking = self.camera_place(frame)
        pose = fg.FrameTransform(timestamp=timestamp(ns), parent_frame_id=DOME, child_frame_id=child,
                                 translation=_vec(at * CM), rotation=_quat(looking))
        width, height = (int(x) for x in frame["resolution_px"])
        K = self.dome.K[vp]
        corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
        rays = np.c_[(corners - K[:2, 2]) / np.diag(K)[:2], np.ones(4)] * FRUSTUM_DEPTH_M
        segments = [np.zeros(3), rays[0], np.zeros(3), rays[1], np.zeros(3), rays[2], np.zeros(3), rays[3],
                    rays[0], rays[1], rays[1], rays[2], rays[2], rays[3], rays[3], rays[0]]
        frustum = fg.SceneEntity(
            timestamp=timestamp(ns), frame_id=child, id=child, frame_locked=True,
            lines=[fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True,
                                    points=[_point(p) for p in segments], color=_color(CAMERA_COLOR),
                                    pose=fg.Pose(position=fg.Vector3(x=0.0, y=0.0, z=0.0), orientation=IDENTITY))],
            texts=[fg.TextPrimitive(pose=fg.Pose(position=fg.Vector3(x=0.0, y=0.0, z=-0.05), orientation=IDENTITY),
                                    billboard=True, font_size=14.0, scale_invariant=True, color=_color(CAMERA_COLOR),
                                    text=f"{'drone' if frame.get('camera_pose') is not None else 'cam'} {cam} "
                                         f"@ {self.dome.names[vp]}")])
        calibration = fg.CameraCalibration(timestamp=timestamp(ns), frame_id=child, width=width, height=height,
                                           distortion_model="plumb_bob", D=[float(d) for d in self.dome.dist[vp]],
                                           K=[float(k) for k in K.ravel()],
                                           P=[float(p) for p in np.c_[K, np.zeros(3)].ravel()])
        self.frusta[cam] = frustum
        out = [(TOPIC_TF, pose), (TOPIC_CAMERAS, fg.SceneUpdate(entities=[self.frusta[c] for c in sorted(self.frusta)])),
               (calibration_topic(cam), calibration)]
        if frame.get("image") is not None and frame.get("image_encoding") == "jpeg":
            iw, ih = frame["image_size_px"]
            self.image_scale[cam] = (iw / width, ih / height)
            out.append((image_topic(cam), fg.CompressedImage(timestamp=timestamp(ns), frame_id=child,
                                                              data=frame["image"], format="jpeg")))
        return out

    def skeletons(self, topic, ns, joints_cm, ids, colors, lifetime_s=0.5):
        """People (P, J, 3) cm with NaN where unknown -> one entity per person: joints and bones."""
        entities = []
        for person, ident in zip(joints_cm, ids):
            known = np.isfinite(person).all(-1)
            if not known.any():
                continue
            rgba = _color(colors(int(ident)))
            spheres = [fg.SpherePrimitive(pose=fg.Pose(position=_vec(p * CM), orientation=IDENTITY),
                                          size=fg.Vector3(x=0.05, y=0.05, z=0.05), color=rgba)
                       for p in person[known]]
            bones = BONES[known[BONES].all(1)].ravel()
            lines = [fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineList, thickness=0.02, color=rgba,
                                      points=[_point(p * CM) for p in person[bones]],
                                      pose=fg.Pose(position=fg.Vector3(x=0.0, y=0.0, z=0.0), orientation=IDENTITY))]
            entities.append(fg.SceneEntity(timestamp=timestamp(ns), frame_id=DOME, id=f"person_{ident}",
                                           lifetime=fg.Duration(sec=0, nsec=int(lifetime_s * 1e9)),
                                           spheres=spheres, lines=lines if len(bones) else []))
        return [(topic, fg.SceneUpdate(entities=entities))]

    def pose3d(self, m):
        joints = joints_from_wire(m["people"])[..., :3]
        return self.skeletons(TOPIC_POSE3D, m["capture_ns"], joints, m["ids"], person_color)

    def truth(self, m):
        joints = np.where(m["valid"][..., None], m["joints_cm"], np.nan)
        return self.skeletons(TOPIC_TRUTH, m["capture_ns"], joints, range(len(joints)), lambda i: TRUTH_COLOR)

    def keypoints(self, m):
        """A `pose2d` message -> the camera's 2D joints and bones over its image."""
        people = joints_from_wire(m["people"])
        people[..., :2] *= self.image_scale.get(m["camera"], (1.0, 1.0))  # onto the camera's image, if drawn
        points = []
        for person, ident in zip(people, m["ids"]):
            known = np.isfinite(person[:, :2]).all(-1)
            rgba = _color(person_color(int(ident)))
            points.append(fg.PointsAnnotation(timestamp=timestamp(m["capture_ns"]),
                                              type=fg.PointsAnnotationType.Points, thickness=6.0,
                                              points=[fg.Point2(x=float(x), y=float(y)) for x, y in person[known, :2]],
                                              outline_color=rgba, fill_color=rgba))
            bones = BONES[known[BONES].all(1)].ravel()
            if len(bones):
                points.append(fg.PointsAnnotation(timestamp=timestamp(m["capture_ns"]),
                                                  type=fg.PointsAnnotationType.LineList, thickness=2.0,
                                                  points=[fg.Point2(x=float(x), y=float(y))
                                                          for x, y in person[bones, :2]],
                                                  outline_color=rgba))
        return [(keypoints_topic(m["camera"]), fg.ImageAnnotations(points=points))]


VIEWPOINTS_EVERY_TICKS = 10  # the dome is redrawn once a second, for viewers that join late
STATS_SCHEMA = {"title": "maopose.stats", "type": "object",
                "properties": {"tick": {"type": "integer"}, "capture_to_commit_ms": {"type": "number"},
                               "consensus_ms": {"type": "number"}, "fallbacks": {"type": "integer"},
                               "mpjpe_mm": {"type": "number"}, "target_mpjpe_mm": {"type": "number"}}}


def drawings(drawer, kind, m):
    """(topic, Foxglove message or JSON) pairs for one good bus message."""
    if kind == "frame":
        return drawer.camera(m)
    if kind == "pose2d":
        return drawer.keypoints(m)
    if kind == "pose3d":
        return drawer.pose3d(m)
    if kind == "truth":
        return drawer.truth(m)
    if kind == "commit":
        stats = {"tick": m["tick"], "capture_to_commit_ms": (m["commit_ns"] - m["capture_ns"]) / 1e6,
                 "consensus_ms": m["consensus_s"] * 1e3, "fallbacks": len(m["fallbacks"])}
        out = [(TOPIC_STATS, stats)]
        if (m["tick"] % VIEWPOINTS_EVERY_TICKS == 0 or m["tick"] < 0) and not drawer.moving:
            out += drawer.viewpoints(m["capture_ns"], active=m["targets"])
        return out
    if kind == "eval":
        stats = {"tick": m["tick"], "mpjpe_mm": m["mpjpe_mm"]}
        if m.get("target_mpjpe_mm") is not None:
            stats["target_mpjpe_mm"] = m["target_mpjpe_mm"]
        return [(TOPIC_STATS, stats)]
    if kind == "drones":
        return drawer.drones(m)
    return []
