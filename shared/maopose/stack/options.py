"""What a run of the stack is: every setting, declared once (StackOptions), the layout for the
host, the policy by default, and the real-time priority of the tick's services."""

import os
from dataclasses import dataclass
from pathlib import Path

from ..plumbing.settings import (DEFAULT_FUSION_DEADLINE_MS, DEFAULT_PLAN_DEADLINE_MS, DEFAULT_RATE_HZ,
                                 DEFAULT_READY_DEADLINE_MS)

SHIPPED_MODELS = Path(__file__).resolve().parents[3] / "models"
RT_PRIORITY = 10


def rt_priority(options):
    """The SCHED_FIFO priority of REALTIME_SERVICES: as asked, else RT_PRIORITY with --low-latency at
    a clocked rate. Free-running, the tick's services never sleep and under SCHED_FIFO leave fusion
    nothing (measured: 61 ticks/s with 3D poses 4 s behind), so --rate 0 keeps the normal scheduler."""
    if options.rt_priority is not None:
        return options.rt_priority
    return RT_PRIORITY if options.low_latency and options.rate > 0 else 0


@dataclass
class StackOptions:
    """A run of the stack; every field but the scene's (settings.add_scene_flags) and `prefix` is a
    flag of `maopose up` and `maopose bench`, its docstring the flag's help (cli.add_stack_flags)."""
    scene: str = "mafia"
    world: str = "dome"
    drones: str = ""
    people: int = None
    cameras: int = 5
    """number of moving cameras"""
    dome: str = "hd"
    calibration: str = None
    detector: str = ""
    seed: int = 0
    """the scene `maopose eval --seeds 1 --seed-base N` runs"""
    fps: float = 10.0
    policy: str = None
    """maopose=PATH (agents) | random | anglespread | greedy | greedy-expected | greedy-lagged | fixed |
    best-static | fixed=V,V,... | actor=PATH; default: the shipped models/maopose-<N>cam.pt"""
    rate: float = DEFAULT_RATE_HZ
    """ticks per second; 0 free-running"""
    frames: int = None
    """stop after this many ticks (and the scene has this many frames)"""
    seconds: float = None
    """stop this long after the first tick"""
    ready_deadline_ms: float = DEFAULT_READY_DEADLINE_MS
    """how long after a tick's slot an agent may still be waiting for its feature"""
    plan_deadline_ms: float = DEFAULT_PLAN_DEADLINE_MS
    """how long one agent may take to answer its plan query, after that"""
    round_start: str = "ready"
    """when the coordinator starts Consensus: once every agent's feature is encoded (ready), or at the
    clock's slot with each agent answering when its feature is in (slot)"""
    fusion_deadline_ms: float = DEFAULT_FUSION_DEADLINE_MS
    """fusion fuses a tick this long after its capture even if some views are missing"""
    log_dir: str = None
    """where the services' logs go (default: a new temp dir)"""
    prefix: str = "maopose"
    record: str = None
    """record the session to this MCAP file"""
    live: bool = False
    """serve a live Foxglove view (WebSocket, foxglove-sdk)"""
    live_port: int = 8765
    """the live view's port"""
    layout: str = "custom"
    """where the learned agents and their backbones run: a process each per camera (per-camera), or all in
    one process (one-process); auto (the command's default): one process on a host with fewer cores
    than half the per-camera layout's services; custom: as the three flags below lay them out"""
    cameras_per_backbone: int = 1
    """cameras served by one backbone process"""
    agents_per_process: int = 1
    """agents served by one agent process"""
    onboard_backbone: bool = False
    """each agent process runs its cameras' backbone itself, as a camera's onboard computer would,
    instead of reading their features from backbone processes (learned policies)"""
    low_latency: bool = False
    """keep the CPUs out of idle states during the run (Linux PM QoS) and, at a clocked rate, run
    world, backbones, agents and coordinator under SCHED_FIFO (needs root)"""
    rt_priority: int = None
    """SCHED_FIFO priority of world, backbones, agents and coordinator, 1-99; 0: the normal scheduler
    (default: 10 with --low-latency at a --rate above 0, else 0)"""
    zenoh_mode: str = "peer"
    """services join the bus as peers (peer) or as clients of this process's router (client)"""
    link_delay_ms: float = None
    """run the backbones and agents as a second host behind their own router, its link to this one
    delayed this much each way (with --zenoh-mode client; link.DelayLine)"""
    metrics_host: str = "127.0.0.1"
    """the address every service serves its metrics on (127.0.0.1: this machine only; 0.0.0.0 for a
    Prometheus elsewhere; env MAOPOSE_METRICS_HOST)"""
    backend: str = "sim"
    """the 2D backbone: sim (the detector model), cnn[=PATH] (Lightweight OpenPose on rendered images;
    default models/backbone-small.pt) or onnx=FILE"""
    tta: str = "none"
    """a CNN backbone's test-time augmentation: rotate also reads each image turned 90, 180 and 270 degrees"""
    images: bool = False
    """render every camera's image into its frame (on by itself for a CNN backbone; a recording then
    shows what each camera saw)"""
    secure: str = None
    """run the rig on a bus only it can write to: TLS with client certificates from this folder
    (`maopose certs DIR`) and the router's access control; services join as clients"""


# the flags' choices, where a field takes only some values
CHOICES = {"round_start": ("ready", "slot"), "zenoh_mode": ("peer", "client"),
           "layout": ("auto", "per-camera", "one-process"), "tta": ("none", "rotate")}


LAYOUTS = ("auto", "per-camera", "one-process", "custom")


def fits_one_process(cameras, cpus=None):
    """The layout for a host: with fewer cores than half the services a layout of one process per
    camera (2 + 2 per camera, and the coordinator) spends its ticks waiting for a core, and every
    camera's backbone and agent in one process commits sooner (docs/BENCHMARKS.md)."""
    cpus = cpus or os.cpu_count() or 1
    return cpus < (3 + 2 * cameras) / 2


def layout_line(options):
    """How the cameras' backbones and agents are laid out, in words (the first line of `maopose up`)."""
    if options.onboard_backbone and options.agents_per_process >= options.cameras:
        return (f"layout: every camera's backbone and agent in one process ({os.cpu_count()} CPUs: fewer cores "
                f"than half of a per-camera layout's {3 + 2 * options.cameras} services)")
    if options.agents_per_process == 1 and options.cameras_per_backbone == 1 and not options.onboard_backbone:
        return f"layout: a backbone and an agent process per camera ({os.cpu_count()} CPUs)"
    return (f"layout: {options.cameras_per_backbone} camera(s) per backbone process, {options.agents_per_process} "
            f"agent(s) per process" + (", backbones on board" if options.onboard_backbone else ""))


def default_policy(cameras, dome, world="dome"):
    """The shipped checkpoint for this camera count (and world), where the dome's images give the
    features it was trained on; otherwise random."""
    from ..policy import checkpoint
    from ..world import features

    shipped = SHIPPED_MODELS / (f"maopose-{cameras}cam.pt" if world == "dome" else f"maopose-drones-{cameras}cam.pt")
    if not shipped.is_file():
        return "random"
    trained_on = tuple(checkpoint.read(shipped)["meta"]["feature_shape"])
    fits = trained_on == features.feature_shape(tuple(dome.resolution[0])).as_tuple()
    return f"maopose={shipped}" if fits else "random"
