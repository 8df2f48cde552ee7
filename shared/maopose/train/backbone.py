"""`maopose train-backbone`: a small Lightweight OpenPose trained from scratch on rendered
photographs of the training scenes (heat-map and PAF regression, L2 at every stage, Adam), with a
progress bar, a CSV log, validation on held-out photographs and a checkpoint of the best."""

import csv
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..backbones.keypoints import from_coco, group, targets, to_coco
from ..backbones.openpose import LightweightOpenPose, NetConfig, normalise
from ..backbones.scoring import score
from ..backbones.views import PhotographedScenes
from ..dome import load_panoptic
from ..errors import InputError
from ..world.photographs import ViewMix
from .args import BackboneArgs

TRAIN_SEED_BASE, VAL_SEED_BASE = 3000, 3900


def resized(view, size_px):
    """A view's image and keypoints at the network's input size."""
    import cv2

    h, w = view.image.shape[:2]
    scale = np.array(size_px, float) / (w, h)
    image = cv2.resize(view.image, tuple(size_px), interpolation=cv2.INTER_AREA)
    return image, view.uv_px * scale


def batch_of(scenes, rng, n, size_px):
    """n photographs as (images (n, h, w, 3) uint8, heat maps (n, 19, H, W), PAFs (n, 38, H, W)):
    every keypoint in the image is taught, hidden ones too (as COCO labels occluded keypoints)."""
    images, heats, pafs = [], [], []
    for _ in range(n):
        view = scenes.sample(rng)
        image, uv = resized(view, size_px)
        heat, paf = targets(to_coco(uv), to_coco(view.in_image[..., None])[..., 0], size_px)
        images.append(image), heats.append(heat), pafs.append(paf)
    return np.stack(images), torch.from_numpy(np.stack(heats)), torch.from_numpy(np.stack(pafs))


def scaled(people, size_px, view):
    """Detected people at the network's input size -> at the view's size."""
    h, w = view.image.shape[:2]
    out = people.copy()
    out[..., :2] *= np.array((w, h), float) / np.array(size_px, float)
    return out


def detect(net, images):
    """People (n, J, 3) at the input size for each image, by the network's last stage."""
    with torch.inference_mode():
        _, stages = net(normalise(images))
    heat, paf = (t.numpy() for t in stages[-1])
    return [from_coco(group(h, p)) for h, p in zip(heat, paf)]


def cosine(start, end, spent):
    """The learning rate when `spent` (0..1) of the budget is gone: a half cosine from start to end."""
    return end + (start - end) * 0.5 * (1.0 + np.cos(np.pi * min(max(spent, 0.0), 1.0)))


def initialise(net, config, path):
    """Load a train-backbone checkpoint's weights into `net` (fine-tuning): its step and commands."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
        saved_config = saved["config"]
    except (OSError, RuntimeError, KeyError, TypeError) as exc:
        raise InputError(f"--init {path}: not a train-backbone checkpoint ({exc})") from None
    if saved_config != config.as_dict():
        raise InputError(f"--init {path}: a network of {saved_config}, not the one asked ({config.as_dict()})")
    net.load_state_dict(saved["state_dict"])
    meta = saved.get("meta", {})
    return int(meta.get("step", 0)), list(meta.get("commands", []))


def commit():
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return ""


def train(args: BackboneArgs, command=""):
    out = Path(args.out or f"models/backbone-{args.name}.pt")
    last, log_path = out.with_suffix(".pt.last"), out.with_suffix(".csv")
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    size = (args.input_width, args.input_height)
    config = NetConfig(width=args.width, channels=args.channels, refinement_stages=args.refinement_stages,
                       input_size_px=size)
    dome = load_panoptic(kind="hd")
    scenes = args.scenes.split(",")
    mix = ViewMix(high_view_share=args.high_view_share)
    training = PhotographedScenes(dome, scenes, range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + args.train_seeds), mix=mix,
                                  size_px=size)  # drawn at the input size: no resize
    validation = PhotographedScenes(dome, scenes, range(VAL_SEED_BASE, VAL_SEED_BASE + 4), mix=mix)
    val_rng = np.random.default_rng(VAL_SEED_BASE)
    val_views = [validation.sample(val_rng) for _ in range(args.val_views)]
    val_images = np.stack([resized(v, size)[0] for v in val_views])

    net = LightweightOpenPose(config)
    optimizer = torch.optim.Adam(net.parameters(), lr=args.learning_rate)
    start_step, best, commands = 0, float("inf"), [command]
    if args.init:
        start_step, commands = initialise(net, config, args.init)
        commands = commands + [command]
    if args.resume:
        if not last.is_file():
            raise InputError(f"--resume: {last} not found")
        state = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(state["state_dict"]), optimizer.load_state_dict(state["optimizer"])
        for param_group in optimizer.param_groups:  # --learning-rate holds from the resumed step on
            param_group["lr"] = args.learning_rate
        start_step, best, commands = state["step"], state["best"], state["commands"] + [command]
    log_file = open(log_path, "a" if args.resume else "w", newline="")
    log = csv.writer(log_file)
    if not args.resume:
        log.writerow(["step", "loss", "heatmap_loss", "paf_loss", "images_per_s", "val_visible_px", "val_hidden_px",
                      "val_people_found", "minutes"])
    started = time.monotonic()
    window_start, window_images = time.monotonic(), 0
    meta = {"name": args.name, "trained_on": {"scenes": scenes, "seeds": [TRAIN_SEED_BASE,
            TRAIN_SEED_BASE + args.train_seeds - 1], "view_mix": asdict(mix)}, "args": asdict(args)}
    for step in tqdm(range(start_step, args.steps), desc="backbone", file=sys.stderr, initial=start_step,
                     total=args.steps):
        if args.final_learning_rate:
            spent = (step - start_step) / max(args.steps - start_step, 1)
            if args.max_minutes:
                spent = max(spent, (time.monotonic() - started) / (60 * args.max_minutes))
            for param_group in optimizer.param_groups:
                param_group["lr"] = cosine(args.learning_rate, args.final_learning_rate, spent)
        # 1. collect a batch of rendered photographs and their targets
        images, heat_t, paf_t = batch_of(training, rng, args.batch, size)
        # 2. forward every stage, L2 on heat maps and PAFs
        net.train()
        _, stages = net(normalise(images))
        heat_loss = sum(((h - heat_t) ** 2).mean() for h, _ in stages)
        paf_loss = sum(((p - paf_t) ** 2).mean() for _, p in stages)
        loss = heat_loss + paf_loss
        # 3. update
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        window_images += args.batch
        # 4. log, validate, keep the best
        row = None
        if (step + 1) % args.validate_every == 0 or step + 1 == args.steps:
            net.eval()
            s = score(val_views, [scaled(people, size, v) for people, v in zip(detect(net, val_images), val_views)])
            rate = window_images / (time.monotonic() - window_start)
            window_start, window_images = time.monotonic(), 0
            row = [step + 1, loss.item(), heat_loss.item(), paf_loss.item(), round(rate, 2),
                   s["visible_joint_error_px"], s["hidden_joint_error_px"], s["people_found"],
                   round((time.monotonic() - started) / 60, 2)]
            # the error of the people found, made worse by the people missed: a net that finds no one is not best
            quality = (s["visible_joint_error_px"] or 1e3) / max(s["people_found"] or 0.0, 0.05)
            s = {k: v for k, v in s.items() if not k.startswith("by_")}
            checkpoint = {"config": config.as_dict(), "state_dict": net.state_dict(),
                          "meta": {**meta, "step": step + 1, "validation": s, "commands": commands,
                                   "commit": commit()}}
            if quality < best:
                best = quality
                torch.save(checkpoint, out)
            torch.save({"state_dict": net.state_dict(), "optimizer": optimizer.state_dict(), "step": step + 1,
                        "best": best, "commands": commands}, last)
            log.writerow(row)
            log_file.flush()
        if args.max_minutes and time.monotonic() - started > 60 * args.max_minutes:
            break
    log_file.close()
    if not out.exists():
        return {}
    best_net = LightweightOpenPose(config)
    saved = torch.load(out, weights_only=False)
    best_net.load_state_dict(saved["state_dict"])
    best_net.eval()
    full = score(val_views, [scaled(p, size, v) for p, v in zip(detect(best_net, val_images), val_views)])
    write_card(out, saved["meta"], config, full)
    return saved["meta"]["validation"]


def write_card(out, meta, config, validation):
    """models/backbone-<name>.md: what the network is, what it was trained on, how it does."""
    mix = meta["trained_on"]["view_mix"]

    def fmt(x):
        return "-" if x is None else f"{x:.2f}"

    rows = "\n".join(f"| {b['elevation_deg'][0]} to {b['elevation_deg'][1]} | {b['people']} | "
                     f"{fmt(b['visible_joint_error_px'])} | {fmt(b['hidden_joint_error_px'])} | "
                     f"{fmt(b['people_found'])} |"
                     for b in validation["by_elevation"])
    text = f"""# Backbone `{meta['name']}` ({Path(out).name})

Lightweight OpenPose (`backbones/openpose.py`) at width {config.width}, {config.channels} CPM channels,
{config.refinement_stages} refinement stage(s), input {config.input_size_px[0]}x{config.input_size_px[1]} px
(frames are resized to it), trained by `maopose train-backbone` for {meta['step']} steps in all (the commands below).

**Data.** Rendered photographs (`world/photographs.py`, `world/render.py`) of the procedural scenes
{', '.join(meta['trained_on']['scenes'])} at seeds {meta['trained_on']['seeds'][0]}-{meta['trained_on']['seeds'][1]}
(never the evaluation seeds). **Viewpoint mix**: as ordinary photographs, most near eye level
(elevation drawn from N({mix['eye_level_deg'][0]}, {mix['eye_level_deg'][1]}) degrees), a share of
{mix['high_view_share']:.0%} from high above ({mix['high_view_deg'][0]}-{mix['high_view_deg'][1]} degrees), as the
public 2D pose datasets are: the network is meant to be as unsure of steep top-down views as real
backbones trained on photographs are.

**Validation** ({validation['people']} people in held-out photographs, seeds 3900+, errors in px at
456x256): visible joints {fmt(validation['visible_joint_error_px'])} px, hidden joints
{fmt(validation['hidden_joint_error_px'])} px, people found {fmt(validation['people_found'])}.

| elevation (deg) | people | visible joints (px) | hidden joints (px) | found |
|---|---|---|---|---|
{rows}

On the rig's own cameras (the dome's viewpoints, evaluation seeds): `maopose bench backbone --backend
cnn={out}` (docs/BENCHMARKS.md, "The CNN backbone").

Commands: {'; '.join(c for c in meta['commands'] if c)} (commit {meta.get('commit', '')[:12]}).
"""
    Path(out).with_suffix(".md").write_text(text)
