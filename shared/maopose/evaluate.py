"""Evaluation: policies x camera counts x seeds on a scene -> the paper's tables (mean (std) over seeds)."""

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import dome as dome_mod
from .fusion.reconstruct import FusionConfig, Reconstructor
from .errors import InputError
from .metrics import SUCCESS_MM, mpjpe_mm, target_mpjpe_mm, visibility_reward
from .policy.planner import make_planner
from .world.detector import DetectorConfig, default_detector
from .world.drones import DroneConfig, DroneWorld
from .world.scenes import make_people, shift_floor
from .world.simulation import World

WORLDS = ("dome", "drones")


@dataclass
class Episode:
    viewpoints: np.ndarray          # (T, N) viewpoint of each camera at each frame
    mpjpe_mm: np.ndarray            # (T,)
    camdist_cm: np.ndarray          # (T,) 0 at the first frame
    reward_q: np.ndarray            # (T,) visibility reward of the chosen views
    collisions: np.ndarray          # (T,) cameras sharing a viewpoint (drones: nearer than their clearance)
    target_mpjpe_mm: np.ndarray = None   # (T,) the followed person's, in a world that follows one
    speed_cm_s: np.ndarray = None        # (T,) the fastest camera's speed
    estimates_cm: list = field(default_factory=list)
    fresh: list = field(default_factory=list)      # (P, J) per frame: triangulated then, not carried


def run_episode(world, planner, n_cameras, seed, fusion=FusionConfig(), keep_estimates=False):
    """Run one planner over all frames of a world. The planner chooses the viewpoints for frame t
    from what it has seen up to t-1 (an oracle may read frame t's truth)."""
    world.dome.check_cameras(n_cameras)
    recon = Reconstructor(fusion, world.people.fps)
    planner.reset(world, n_cameras, np.random.default_rng([seed, 1]))
    T = world.frames
    out = Episode(np.zeros((T, n_cameras), int), np.zeros(T), np.zeros(T), np.zeros(T), np.zeros(T, int),
                  np.full(T, np.nan), np.zeros(T))
    previous = None
    for t in range(T):
        vps = np.asarray(planner.select(t, previous, recon))
        shot = world.shoot(t, vps, previous)
        estimate = recon.update(shot.cameras, shot.observation.detections)
        world.follow(t, estimate)
        truth, valid = world.truth(t)
        out.viewpoints[t] = vps
        out.mpjpe_mm[t] = mpjpe_mm(estimate, truth, valid)
        if world.target is not None:
            out.target_mpjpe_mm[t] = target_mpjpe_mm(estimate, truth, valid, world.target)
        out.camdist_cm[t] = float(shot.travel_cm.mean())
        out.speed_cm_s[t] = float(shot.travel_cm.max()) * world.people.fps
        out.reward_q[t] = float(visibility_reward(shot.observation.detections))
        out.collisions[t] = shot.collisions.sum()
        if keep_estimates:
            out.estimates_cm.append(estimate)
            out.fresh.append(recon.fresh)
        if hasattr(planner, "observe"):
            planner.observe(t, vps, shot.observation)
        previous = vps
    return out


@dataclass
class EvalSettings:
    scene: str = "mafia"
    cameras: tuple = (5,)
    frames: int = 200
    seeds: int = 5
    seed_base: int = 0
    fps: float = 10.0
    people: int = None
    dome: str = "hd"
    calibration: str = None
    policies: tuple = ("random", "anglespread", "greedy", "fixed")
    detector: DetectorConfig = field(default_factory=default_detector)
    fusion: FusionConfig = FusionConfig()
    backend: str = "sim"    # the 2D backbone: sim (the detector model) or a pixel one (cnn[=PATH], onnx=FILE)
    world: str = "dome"     # dome (the studio) or drones (open space, world/drones.py)
    drones: DroneConfig = DroneConfig()

    def as_dict(self):
        d = {k: getattr(self, k) for k in ("scene", "frames", "seeds", "seed_base", "fps", "people", "dome",
                                             "calibration", "backend", "world")}
        if self.world == "drones":
            d["drones"] = self.drones.as_dict()
        d["cameras"] = list(self.cameras)
        d["policies"] = [policy_name(p) for p in self.policies]
        d["detector"] = self.detector.as_dict()
        d["fusion"] = self.fusion.as_dict()
        return d


def policy_name(spec):
    """A baseline's name (a given rig's with its viewpoints), or a checkpoint's file stem for `kind=PATH`."""
    if spec.startswith("fixed="):
        return spec
    return Path(spec.split("=", 1)[1]).stem if "=" in spec else spec


def make_world(settings, seed, dome=None, cache=True, shift_cm=0.0, anchor="target", centre_from="estimate"):
    """The settings' world at `seed`; for drones, on `anchor`'s viewpoints (world/drones.py)."""
    if settings.world == "drones":
        if settings.backend != "sim":
            raise InputError(f"--world drones --backend {settings.backend}: the drones' world has the sim "
                             "backbone only (no renderer for open space yet)")
        people = make_people(settings.scene, settings.frames, settings.fps, settings.people, seed,
                             area_m=settings.drones.area_m)
        return DroneWorld(people, settings.drones, seed, settings.detector, cache, anchor, centre_from,
                          settings.scene, max(settings.cameras))
    if settings.world != "dome":
        raise InputError(f"--world {settings.world!r}: expected one of {', '.join(WORLDS)}")
    dome = dome or dome_mod.from_spec(settings.dome, settings.calibration)
    people = make_people(settings.scene, settings.frames, settings.fps, settings.people, seed)
    if shift_cm:
        people = shift_floor(people, shift_cm, seed)
    return World(people, dome, seed, settings.detector, cache, pixels=pixels_of(settings, dome, seed),
                 scene=None if shift_cm else settings.scene)


def pixels_of(settings, dome, seed):
    """The in-process pixel backbone of settings.backend (None for the detector model)."""
    if settings.backend == "sim":
        return None
    from .backbones import make_backend
    from .backbones.in_process import PixelDetections
    from .world.video import video_frames

    return PixelDetections(make_backend(settings.backend, threads=1), seed,
                           video_frames(settings.scene, dome, settings.fps))


def _run_task(args):
    settings, seed, n = args
    world = make_world(settings, seed)  # one world per task, shared by every policy
    out = {}
    for spec in settings.policies:
        planner = make_planner(spec, settings.world)
        anchored = world if planner.anchor == "target" else world.anchored(planner.anchor)
        out[(spec, n, seed)] = run_episode(anchored, planner, n, seed, settings.fusion)
    return out


def evaluate(settings, jobs=1, progress=None):
    """Every policy x camera count x seed, `jobs` processes in parallel. Returns the episodes by
    (policy, cameras, seed) and the summary rows."""
    if settings.world == "drones":
        world = make_world(replace(settings, frames=1), settings.seed_base)  # refuses bad limits at once
        dome = world.dome
    else:
        dome = dome_mod.from_spec(settings.dome, settings.calibration)
    for n in settings.cameras:
        dome.check_cameras(n)
    for spec in settings.policies:  # fail on a bad name or checkpoint before any work
        planner = make_planner(spec, settings.world)
        for n in settings.cameras:
            if hasattr(planner, "check"):
                planner.check(dome, n)
    tasks = [(settings, settings.seed_base + k, n) for k in range(settings.seeds)
             for n in settings.cameras]
    episodes = {}
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing
        # spawn, not fork: a forked child of a process that has run torch can hang in its thread pool
        with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            for done in pool.imap_unordered(_run_task, tasks):
                episodes.update(done)
                if progress is not None:
                    progress.update(len(done))
    else:
        for task in tasks:
            episodes.update(_run_task(task))
            if progress is not None:
                progress.update(len(settings.policies))
    rows = []
    for spec in settings.policies:
        for n in settings.cameras:
            runs = [episodes[(spec, n, settings.seed_base + k)] for k in range(settings.seeds)]
            m = np.array([r.mpjpe_mm.mean() for r in runs])
            c = np.array([r.camdist_cm[1:].mean() if len(r.camdist_cm) > 1 else 0.0 for r in runs])
            rows.append({"policy": policy_name(spec), "cameras": n,
                         "mpjpe_mm": {"mean": float(m.mean()), "std": float(m.std())},
                         "camdist_cm": {"mean": float(c.mean()), "std": float(c.std())},
                         "reward_q": float(np.mean([r.reward_q.mean() for r in runs])),
                         "collisions_per_frame": float(np.mean([r.collisions.mean() for r in runs]))})
            if settings.world == "drones":
                rows[-1].update(target_rows(runs))
    return episodes, rows


def target_rows(runs):
    """The drones' figures of one policy's runs: the target's MPJPE, success rate (frames under
    SUCCESS_MM), collisions per 1,000 drone-ticks, the fastest any drone flew."""
    m = np.array([np.nanmean(r.target_mpjpe_mm) for r in runs])
    success = np.array([np.mean(r.target_mpjpe_mm < SUCCESS_MM) for r in runs])
    per_1000 = 1000 * sum(r.collisions.sum() for r in runs) / sum(r.viewpoints.size for r in runs)
    return {"target_mpjpe_mm": {"mean": float(m.mean()), "std": float(m.std())},
            "success_rate": {"mean": float(success.mean()), "std": float(success.std())},
            "collisions_per_1000_drone_ticks": float(per_1000),
            "max_speed_cm_s": float(max(r.speed_cm_s.max() for r in runs))}


def table(rows, metric, cameras):
    """A text table like the paper's: one row per policy, one column per camera count."""
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    cell = {(r["policy"], r["cameras"]): r[metric] for r in rows}
    head = f"{metric:<16}" + "".join(f"{f'{n} cams':>17}" for n in cameras)
    lines = [head, "-" * len(head)]
    for p in policies:
        lines.append(f"{p:<16}" + "".join(f"{cell[(p, n)]['mean']:>9.2f} ({cell[(p, n)]['std']:5.2f})"
                                          for n in cameras))
    return "\n".join(lines)


def markdown(rows, settings):
    cameras = list(settings.cameras)
    out = [f"Scene `{settings.scene}`, {settings.frames} frames at {settings.fps:g} fps, "
           f"{settings.seeds} seeds from {settings.seed_base}, dome `{settings.dome}`; mean (std) over seeds.", ""]
    for metric, title in (("mpjpe_mm", "MPJPE (mm)"), ("camdist_cm", "CamDist (cm)")):
        out += [f"**{title}**", "", "| policy | " + " | ".join(f"{n} cams" for n in cameras) + " |",
                "|---|" + "---|" * len(cameras)]
        cell = {(r["policy"], r["cameras"]): r[metric] for r in rows}
        for p in dict.fromkeys(r["policy"] for r in rows):
            out.append(f"| {p} | " + " | ".join(f"{cell[(p, n)]['mean']:.2f} ({cell[(p, n)]['std']:.2f})"
                                                for n in cameras) + " |")
        out.append("")
    return "\n".join(out)


def write_json(path, settings, rows):
    Path(path).write_text(json.dumps({"settings": settings.as_dict(), "results": rows}, indent=2))


def plot(path, episodes, settings):
    """Per-frame MPJPE and CamDist of the first seed with 5 cameras (or the first count), as the paper's Figure 6."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 5 if 5 in settings.cameras else settings.cameras[0]
    seed = settings.seed_base
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for spec in settings.policies:
        ep = episodes[(spec, n, seed)]
        axes[0].plot(ep.mpjpe_mm, label=policy_name(spec), lw=1.2)
        axes[1].plot(np.arange(1, len(ep.camdist_cm)), ep.camdist_cm[1:], lw=1.2)
    axes[0].set_ylabel("MPJPE (mm)")
    axes[1].set_ylabel("CamDist (cm)")
    axes[1].set_xlabel(f"frame ({settings.fps:g} fps)")
    axes[0].legend(ncol=4, fontsize=8)
    axes[0].set_title(f"{settings.scene}, {n} cameras, seed {seed}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
