"""The pixel benchmarks: `maopose bench render` (views a second on one core, and how far the
images agree with the world's sight) and `maopose bench backbone` (a 2D backbone's speed on a
tick's 5 views and its accuracy on held-out rendered views of the rig's cameras)."""

import time

import cv2
import numpy as np

from .backbones import make_backend
from .backbones.scoring import score
from .backbones.views import dome_views
from .dome import from_spec
from .timing import percentiles_ms
from .world.render import Camera, Renderer, encode_jpeg, visible_in_image
from .world.scenes import make_people
from .world.simulation import World

SCORED_SCENES = ("mafia", "ultimatum", "haggling")


def bench_render(args):
    """Every viewpoint of the dome at --frames ticks (10 by default) of the scene: render and JPEG
    encode on one core, and the share of the joints in the image whose visibility in the image
    (its labels) agrees with `sight`."""
    cv2.setNumThreads(1)  # one core, as the world renders
    dome = from_spec(args.dome, args.calibration)
    frames = args.frames or 10
    people = make_people(args.scene, frames, args.fps, args.people, args.seed)
    world = World(people, dome, seed=args.seed)
    renderer = Renderer(args.seed, chairs=people.chairs)
    cameras = [Camera.of(dome, vp) for vp in range(dome.size)]
    for vp, camera in enumerate(cameras):  # the rig's backdrops are drawn once, before the first tick
        renderer.backdrop(camera, vp)
    agree, total, render_s, encode_s, sizes = 0, 0, [], [], []
    for tick in range(frames):
        joints, valid = world.truth(tick)
        uv, _, inside, seen = world.capture(tick, np.arange(dome.size))
        for vp, camera in enumerate(cameras):
            start = time.perf_counter()
            image = renderer.render(joints, valid, camera, vp)
            middle = time.perf_counter()
            sizes.append(len(encode_jpeg(image)))
            encode_s.append(time.perf_counter() - middle)
            render_s.append(middle - start)
            _, label = renderer.render(joints, valid, camera, vp, labels=True)
            scale = np.array(camera.size_px) / dome.resolution[vp]
            shown = visible_in_image(label, uv[vp] * scale, joints, valid, inside[vp], dome.positions[vp])
            counted = inside[vp] & valid
            agree += int((shown == seen[vp])[counted].sum())
            total += int(counted.sum())
    per_view = np.add(render_s, encode_s)
    return {"views_per_s": float(1.0 / per_view.mean()), "sight_agreement": agree / total,
            "render_only_views_per_s": float(1.0 / np.mean(render_s)), "views": len(per_view),
            "joints_compared": total, "size_px": list(renderer.size_px), "people": int(people.joints_cm.shape[1]),
            "jpeg_kb": float(np.mean(sizes) / 1024), "render_ms": percentiles_ms(render_s),
            "note": "one core (cv2.setNumThreads(1)); views_per_s: render and JPEG encode, as the world does per "
                    "camera; sight_agreement: joints in the image whose visibility in the image (the capsule its "
                    "pixel shows) is what world/sight.py says"}


def _frames_of(views, dome, world=None):
    """`frame` fields of views as the world puts them: the JPEG image, and what the sim backend
    reads (from `world`, the views' own) where it is given."""
    frames = []
    for i, (vp, tick, view) in enumerate(views):
        frame = {"image": encode_jpeg(view.image), "image_encoding": "jpeg", "camera": i % 5, "viewpoint": int(vp),
                 "resolution_px": [int(x) for x in dome.resolution[vp]], "tick": tick}
        if world is not None:
            uv, depth, inside, seen = world.capture(tick, np.array([vp]))
            elevation, facing = world.geometry(tick, np.array([vp]))
            frame.update(seed=world.seed, uv_px=uv[0], depth_cm=depth[0], in_view=inside[0], seen=seen[0],
                         valid=world.truth(tick)[1], elevation_deg=elevation[0], facing_cos=facing[0])
        frames.append(frame)
    return frames


def bench_backbone(args):
    """The backend of --backend on held-out rendered views (scenes mafia, ultimatum and haggling at
    seed --seed-base, every viewpoint of the dome, at --frames ticks 1.5 s apart, 4 by default):
    accuracy as scoring.score gives it, and the time of one tick's 5 views in one batch, beside the
    published size's."""
    dome = from_spec(args.dome, args.calibration)
    backend = make_backend(args.backend, tta=args.tta)
    ticks = tuple(range(0, 15 * (args.frames or 4), 15))  # 1.5 s apart: other poses, not the same one again
    views = [(vp, tick, view) for scene in SCORED_SCENES
             for vp, tick, view in dome_views(dome, scene, args.seed_base, ticks=ticks)]
    detections = []
    if args.backend == "sim":  # the detector model on the same views' true projections
        worlds = {}
        for scene in SCORED_SCENES:
            worlds[scene] = World(make_people(scene, ticks[-1] + 1, 10.0, None, args.seed_base), dome,
                                  seed=args.seed_base)
        for i, (vp, tick, view) in enumerate(views):
            scene = SCORED_SCENES[i // (len(views) // len(SCORED_SCENES))]
            found = worlds[scene].observe(tick, [vp]).detections[0]
            found = found[np.isfinite(found[..., 0]).any(-1)]
            found[..., :2] *= np.array(view.image.shape[1::-1]) / dome.resolution[vp]
            detections.append(found)
    else:
        frames = _frames_of(views, dome)
        for start in range(0, len(frames), 5):
            for frame, out in zip(frames[start:start + 5], backend.infer_batch(frames[start:start + 5])):
                people = out.people.copy()
                people[..., :2] *= np.array(views[0][2].image.shape[1::-1]) / np.array(frame["resolution_px"])
                detections.append(people)
    result = score([v for _, _, v in views], detections)
    repeats = min(args.repeats, 40)
    first_world = World(make_people(SCORED_SCENES[0], ticks[-1] + 1, 10.0, None, args.seed_base), dome,
                        seed=args.seed_base)
    tick = views[0][1]
    five = _frames_of([(vp, tick, v) for vp, t, v in views if t == tick][:5], dome, first_world)
    batch_s = []
    for _ in range(repeats + 2):
        start = time.perf_counter()
        backend.infer_batch(five)
        batch_s.append(time.perf_counter() - start)
    result["batch5_ms"] = percentiles_ms(batch_s[2:])
    result["full_size_batch5_ms"] = _published_size_ms(repeats)
    result.update(backend=args.backend, tta=args.tta, views=len(views), seed_base=args.seed_base,
                  note="batch5_ms: one tick's 5 JPEG frames decoded, inferred in one batch and grouped into people, "
                       "this backend; full_size_batch5_ms: the published Lightweight OpenPose (width 1, 1 "
                       "refinement stage, 456x256) forward on the same batch in PyTorch, untrained weights; errors in "
                       "px at 456x256")
    return result


def _published_size_ms(repeats):
    import torch

    from .backbones.openpose import LightweightOpenPose, normalise

    net = LightweightOpenPose().eval()
    images = np.zeros((5, 256, 456, 3), np.uint8)
    times = []
    with torch.inference_mode():
        for _ in range(min(repeats, 10) + 1):
            start = time.perf_counter()
            net(normalise(images))
            times.append(time.perf_counter() - start)
    return percentiles_ms(times[1:])
