"""Recorded video in the official Panoptic layout: `calibration_<seq>.json`, `hdVideos/hd_00_XX.mp4`
(one per HD camera, 29.97 fps) and `hdPose3d_stage1_coco19/body3DScene_XXXXXXXX.json` (the 3D
poses, when the sequence has them). `--scene panoptic-video:DIR` runs on such a folder, each camera
reading the recorded camera at its viewpoint; `maopose render-panoptic` writes one from the renderer.
"""

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .people import PANOPTIC_FPS

PREFIX = "panoptic-video:"


class PanopticFolder:
    """A sequence folder; every HD camera of its calibration must have its video."""

    def __init__(self, directory, names=None):
        self.dir = Path(directory)
        if not self.dir.is_dir():
            raise InputError(f"--scene {PREFIX}{directory}: no such folder (expected the Panoptic layout: "
                             "calibration_<seq>.json, hdVideos/, hdPose3d_stage1_coco19/)")
        calibrations = sorted(self.dir.glob("calibration_*.json"))
        if not calibrations:
            raise InputError(f"{self.dir}: no calibration_<seq>.json")
        self.calibration = calibrations[0]
        self.poses = self.dir / "hdPose3d_stage1_coco19"
        self.names = names
        self._captures = {}   # name -> (cv2.VideoCapture, index of the next frame it reads)

    def check_videos(self, names):
        """Refuse, naming it, an HD camera of the calibration with no video."""
        for name in names:
            if not self.video_path(name).is_file():
                raise InputError(f"{self.dir}: camera {name} has no video (expected {self.video_path(name)})")

    def video_path(self, name):
        return self.dir / "hdVideos" / f"hd_{name}.mp4"

    def frame(self, name, index):
        """Frame `index` of camera `name`'s video as RGB (h, w, 3) uint8; None past its end."""
        import cv2  # here: every service reads the scene flags through this module, few read video

        capture, at = self._captures.get(name, (None, 0))
        if capture is None:
            capture = cv2.VideoCapture(str(self.video_path(name)))
            if not capture.isOpened():
                raise InputError(f"{self.video_path(name)}: the video does not open")
        if index != at:  # a seek only where the camera jumped: reading on is cheaper
            capture.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, image = capture.read()
        self._captures[name] = (capture, index + 1)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if ok else None


def folder_of(scene):
    return PanopticFolder(scene[len(PREFIX):]) if scene.startswith(PREFIX) else None


def calibration_for(scene, calibration):
    """The calibration a scene runs on: the one given, else a video folder's own, else the default."""
    folder = folder_of(scene) if calibration is None else None
    return str(folder.calibration) if folder else calibration


def video_frames(scene, dome, fps):
    """frame(scene frame, viewpoint) -> RGB image of a `panoptic-video:DIR` scene's recorded camera at
    that viewpoint (None past the video's end); None for any other scene."""
    folder = folder_of(scene)
    if folder is None:
        return None
    folder.check_videos(dome.names)
    return lambda frame, vp: folder.frame(dome.names[vp], video_index(frame, fps))


def video_index(scene_frame, fps):
    """The video frame (29.97 fps) shown at a scene frame sampled at `fps`, as load_panoptic_poses
    samples the poses."""
    return int(round(scene_frame * PANOPTIC_FPS / fps))


def write_panoptic(out, calibration, dome, people, seed=0, size_px=(456, 256), progress=None):
    """A Panoptic sequence folder of rendered video: the calibration, every HD camera's video of
    `people` (sampled at 29.97 fps) and their 3D poses in the official `coco19` format."""
    out = Path(out)
    import cv2

    from .render import Camera, Renderer

    (out / "hdVideos").mkdir(parents=True, exist_ok=True)
    (out / "hdPose3d_stage1_coco19").mkdir(exist_ok=True)
    seq = Path(calibration).stem.split("calibration_", 1)[-1]
    (out / f"calibration_{seq}.json").write_text(Path(calibration).read_text())
    for t in range(people.frames):
        joints, valid = people.joints_cm[t], people.valid[t]
        bodies = [{"id": int(i), "joints19": np.c_[joints[p], np.where(valid[p], 1.0, -1.0)].ravel().round(3).tolist()}
                  for p, i in enumerate(people.ids) if valid[p].any()]
        (out / "hdPose3d_stage1_coco19" / f"body3DScene_{t:08d}.json").write_text(
            json.dumps({"version": 0.7, "univTime": t / PANOPTIC_FPS * 1e3, "fpsType": "hd_29_97", "bodies": bodies}))
    renderer = Renderer(seed, size_px, people.chairs)
    for vp, name in enumerate(dome.names):
        camera = Camera.of(dome, vp, size_px)
        writer = cv2.VideoWriter(str(out / "hdVideos" / f"hd_{name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                 PANOPTIC_FPS, tuple(size_px))
        if not writer.isOpened():
            raise InputError(f"{out}: OpenCV cannot write MP4 video here")
        for t in range(people.frames):
            image = renderer.render(people.joints_cm[t], people.valid[t], camera, vp)
            writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        writer.release()
        if progress:
            progress.update(1)
    return out
