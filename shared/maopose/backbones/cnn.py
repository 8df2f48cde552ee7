"""The CNN backbones: Lightweight OpenPose on the frame's pixels, in PyTorch (`--backend cnn[=PATH]`)
or in onnxruntime (`--backend onnx=FILE`), its heat maps and PAFs grouped into people, mapped onto
the project's skeleton, and its stride-8 maps reduced to the agents' feature shape.

A checkpoint is {"config": NetConfig fields, "state_dict": ..., "meta": {...}} as `maopose
train-backbone` writes it, or the published {"state_dict": ...} (its sizes are then the published
ones). The default is the shipped models/backbone-small.pt.
"""

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..metrics import mean_joint_distance
from ..skeleton import INDEX
from ..world import features
from ..world.render import decode_jpeg, encode_jpeg
from . import Backend, Inference
from .keypoints import HIPS, K18, TO_COCO, from_coco, group, network_input

SHIPPED = Path(__file__).resolve().parents[3] / "models" / "backbone-small.pt"


class TorchNet:
    """A LightweightOpenPose checkpoint run by PyTorch: images -> last stage's heat maps and PAFs."""

    def __init__(self, path=None, threads=None):
        import torch

        from .openpose import LightweightOpenPose, NetConfig, check_state, for_inference, load_published

        path = Path(path or SHIPPED)
        if not path.is_file():
            raise InputError(f"--backend cnn={path}: no such file (expected a checkpoint of maopose train-backbone "
                             "or the published checkpoint_iter_370000.pth)")
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise InputError(f"--backend cnn={path}: not a PyTorch checkpoint ({type(exc).__name__})") from None
        if isinstance(saved, dict) and "config" in saved:
            config = dict(saved["config"])
            config["input_size_px"] = tuple(config["input_size_px"])
            self.net = LightweightOpenPose(NetConfig(**config))
            check_state(self.net, saved["state_dict"], path)
            self.net.load_state_dict(saved["state_dict"])
            self.meta = saved.get("meta", {})
        else:
            self.net = load_published(path)
            self.meta = {"name": "published"}
        self.config = self.net.config
        self.net = for_inference(self.net)
        self.torch = torch
        if threads:
            torch.set_num_threads(threads)

    def __call__(self, images_uint8):
        from .openpose import normalise

        with self.torch.inference_mode():
            features, stages = self.net(normalise(images_uint8).contiguous(memory_format=self.torch.channels_last))
        heat, paf = stages[-1]
        return heat.contiguous().numpy(), paf.contiguous().numpy()


class OnnxNet:
    """An exported network (`maopose export-backbone --onnx`) run by onnxruntime."""

    def __init__(self, path, threads=None):
        import onnxruntime

        if not Path(path).is_file():
            raise InputError(f"--backend onnx={path}: no such file")
        options = onnxruntime.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        # idle pool threads sleep rather than spin: spinning took CPU the rest of the tick needs
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise InputError(f"--backend onnx={path}: not an ONNX model onnxruntime runs "
                             f"({type(exc).__name__})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        w, h = (int(x) for x in meta.get("input_size_px", "456,256").split(","))
        self.config = type("Sizes", (), {"input_size_px": (w, h)})
        self.meta = dict(meta)

    def __call__(self, images_uint8):
        heat, paf = self.session.run(["heatmaps", "pafs"], {"images": network_input(images_uint8)})
        return heat, paf


def agent_feature(heat, paf, shape):
    """The agents' (C, H, W) map from one image's stride-8 heat maps and PAFs: a heat map per
    joint of the project's skeleton (the pelvis from the hips), the limbs' field strength (where
    the skeleton is) and the weak peaks (where the network is unsure: the occlusion cue), resized
    to the sim backbone's grid so that one agent reads either."""
    joint_maps = heat[np.where(TO_COCO >= 0, TO_COCO, 0)]
    joint_maps[INDEX["body_center"]] = heat[list(HIPS)].mean(0)
    strength = np.hypot(paf[0::2], paf[1::2]).max(0)
    top = heat[:K18].max(0)
    unsure = np.where((top > 0.1) & (top < 0.5), top, 0.0)
    maps = np.concatenate([joint_maps, strength[None], unsure[None]]).clip(0, 1).astype(np.float32)
    C, H, W = shape
    # OpenCV's area resize takes at most 4 channels at once: the maps go 4 by 4, (h, w, 4) each
    hwc = maps.transpose(1, 2, 0)
    resized = [cv2.resize(np.ascontiguousarray(hwc[..., k:k + 4]), (W, H), interpolation=cv2.INTER_AREA)
               for k in range(0, len(maps), 4)]
    return np.concatenate([r.reshape(H, W, -1) for r in resized], -1).transpose(2, 0, 1).astype(features.WIRE_DTYPE)


class CnnBackend(Backend):
    """2D people from the frame's image: any network with (images -> heat maps, PAFs).

    `tta="rotate"` (the second paper's test-time augmentation for hard frames): the network also
    reads the image turned 90, 180 and 270 degrees; each person found is taken from the turn whose
    pose is most confident and most coherent with that camera's previous frame."""
    name = "cnn"

    def __init__(self, net, tta="none"):
        if tta not in TTA:
            raise InputError(f"--tta {tta!r}: expected one of {', '.join(TTA)}")
        self.net, self.tta = net, tta
        self.previous = {}   # camera -> its last frame's people (n, J, 3), for the rotations' choice

    def feature_shape(self, resolution_px):
        return features.feature_shape(tuple(resolution_px)).as_tuple()

    def infer(self, frame):
        return self.infer_batch([frame])[0]

    def infer_batch(self, frames):
        """One forward pass over the tick's images (two more with --tta rotate); each frame's people
        in its calibration's pixels."""
        size = tuple(self.net.config.input_size_px)
        images = np.stack([image_of(f, size) for f in frames])
        heat, paf = self.net(images)
        found = [from_coco(group(h, p)) for h, p in zip(heat, paf)]            # (n, J, 3) input px
        if self.tta == "rotate":
            found = [self._rotations(image, people, self.previous.get(f["camera"]), size)
                     for image, people, f in zip(images, found, frames)]
        out = []
        for frame, people, h, p in zip(frames, found, heat, paf):
            self.previous[frame["camera"]] = people
            people = people.copy()
            people[..., :2] *= np.asarray(frame["resolution_px"], float) / np.asarray(size, float)
            feature = agent_feature(h, p, self.feature_shape(frame["resolution_px"]))
            out.append(Inference(people, np.full(len(people), -1, np.int32), 0, feature, len(people)))
        return out

    def warm_up(self, images):
        """A tick's batch of grey frames three times, decoding and grouping included: a network's
        first two passes of a shape took 2-3 times its later ones here."""
        w, h = self.net.config.input_size_px
        grey = encode_jpeg(np.full((h, w, 3), 128, np.uint8))
        frames = [dict(image=grey, image_encoding="jpeg", camera=i, resolution_px=[w, h]) for i in range(images)]
        for _ in range(3):
            self.infer_batch(frames)
        self.previous.clear()

    def _rotations(self, image, upright, previous, size):
        """The people of `image` from its four turns: for each person, the turn that scores best."""
        w, h = size
        candidates = [upright]
        for k in (1, 2, 3):  # turned k quarter turns counter-clockwise; points turned back
            turned = np.ascontiguousarray(np.rot90(image, k))
            heat, paf = self.net(turned[None])
            people = from_coco(group(heat[0], paf[0]))
            candidates.append(unrotate(people, k, (w, h)))
        return choose_people(candidates, previous, scale_px=h)


TTA = ("none", "rotate")
SAME_PERSON_PX = 0.15   # of the image height: two turns' poses this close (mean over joints) are one person


def unrotate(people, k, size_px):
    """Keypoints found in the image turned k quarter turns counter-clockwise (np.rot90) -> in the
    upright image of size (w, h)."""
    w, h = size_px
    out = people.copy()
    x, y = people[..., 0], people[..., 1]
    if k == 1:      # turned (h', w') = (w, h): x' = y, y' = w - 1 - x
        out[..., 0], out[..., 1] = w - 1 - y, x
    elif k == 2:
        out[..., 0], out[..., 1] = w - 1 - x, h - 1 - y
    elif k == 3:
        out[..., 0], out[..., 1] = y, h - 1 - x
    return out


def choose_people(candidates, previous, scale_px):
    """One pose per person from the turns' poses: those of one person (close to each other) are
    compared by mean confidence less their distance to the camera's previous frame (in image
    heights), the best kept."""
    pool = np.concatenate([c for c in candidates if len(c)]) if any(len(c) for c in candidates) else candidates[0]
    if len(pool) == 0:
        return pool
    score = np.nanmean(np.where(pool[..., 2] > 0, pool[..., 2], np.nan), -1)
    if previous is not None and len(previous):
        score = score - np.nan_to_num(mean_joint_distance(pool[..., :2], previous[..., :2]).min(1) / scale_px, posinf=1.0)
    order = np.argsort(-np.nan_to_num(score, nan=-np.inf))
    close = mean_joint_distance(pool[..., :2], pool[..., :2]) < SAME_PERSON_PX * scale_px
    kept, taken = [], np.zeros(len(pool), bool)
    for i in order:  # best first; a pose close to one kept is that person's, not another's
        if not taken[i]:
            kept.append(i)
            taken |= close[i]
    return pool[kept]


def image_of(frame, size_px):
    """The frame's image at the network's input size; a frame without one, or whose image does not
    decode, is refused (ValueError, which the worker counts as a bad message)."""
    if frame.get("image") is None:
        raise ValueError(f"frame of camera {frame['camera']} carries no image (run the world with --images jpeg)")
    image = decode_jpeg(frame["image"]) if frame.get("image_encoding") == "jpeg" else None
    if image is None:
        raise ValueError(f"frame of camera {frame['camera']}: its image does not decode as JPEG")
    if image.shape[1::-1] != tuple(size_px):
        image = cv2.resize(image, tuple(size_px), interpolation=cv2.INTER_AREA)
    return image


def make_cnn(spec_path=None, onnx=False, threads=None, tta="none"):
    return CnnBackend(OnnxNet(spec_path, threads) if onnx else TorchNet(spec_path, threads), tta)


