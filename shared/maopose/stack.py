"""`maopose up`: the whole stack as local processes on loopback zenoh.

This process opens a zenoh router on a free loopback port (no zenohd needed) and watches the bus;
world, backbones and agents (for a learned policy; one process per camera unless
--cameras-per-backbone / --agents-per-process say more), coordinator and fusion run as
`python -m services.<name>` children, connected to it as peers (or clients). Each serves its
Prometheus metrics on its own port.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .backbones import check_backend, needs_images
from .errors import InputError, check_writable
from .monitor import Monitor
from .plumbing.realtime import check_realtime, cpus_awake
from .plumbing.settings import (DEFAULT_FUSION_DEADLINE_MS, DEFAULT_PLAN_DEADLINE_MS, DEFAULT_RATE_HZ,
                       DEFAULT_READY_DEADLINE_MS)
from .supervisor import Supervisor
from .timing import percentiles_ms

SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models"
STALL_S = 10.0  # no commit for this long: a run is stuck, not slow
# --low-latency: the services a tick's commit waits for run under SCHED_FIFO (plumbing/realtime.py); fusion
# and the recorder, which the commit does not wait for, stay under the normal scheduler (making
# fusion real-time too measured worse: it then competes with the agents)
REALTIME_SERVICES = ("world", "backbone", "agent", "coordinator")
# with --link-delay-ms, DEPLOY.md's host B: these join the second router (the rest stay with the rig)
REMOTE_SERVICES = ("backbone", "agent")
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
    """maopose=PATH (agents) | random | anglespread | greedy | greedy-expected | fixed | fixed=V,V,... |
    actor=PATH; default: the shipped models/maopose-<N>cam.pt"""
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


def default_policy(cameras, dome):
    """The shipped checkpoint for this camera count, where the dome's images give the features it
    was trained on (the HD dome's); otherwise random."""
    from .policy import checkpoint
    from .world import features

    shipped = SHIPPED_MODELS / f"maopose-{cameras}cam.pt"
    if not shipped.is_file():
        return "random"
    trained_on = tuple(checkpoint.read(shipped)["meta"]["feature_shape"])
    fits = trained_on == features.feature_shape(tuple(dome.resolution[0])).as_tuple()
    return f"maopose={shipped}" if fits else "random"


def free_port(taken=(), low=20000, high=32000):
    """A free TCP port below Linux's ephemeral range (32768-60999), so that no zenoh session, which
    listens on an ephemeral port, can take it before the service that is given it starts."""
    rng = np.random.default_rng()
    for _ in range(200):
        port = int(rng.integers(low, high))
        if port in taken:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise InputError(f"no free TCP port in {low}-{high}")


def groups(service, cameras, per_process):
    """(process name, camera ids) for `cameras` served `per_process` at a time: agent-0, agent-0-4."""
    for first in range(0, cameras, per_process):
        ids = range(first, min(first + per_process, cameras))
        yield (f"{service}-{first}" if len(ids) == 1 else f"{service}-{first}-{ids[-1]}"), ids


class Stack:
    """The child processes of one run."""

    def __init__(self, options, policy):
        self.o, self.policy = options, policy
        self.log_dir = Path(options.log_dir or tempfile.mkdtemp(prefix="maopose-up-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.router_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.router_port}"
        self.remote_endpoint = self.endpoint  # the second host's router, with --link-delay-ms
        self.procs = {}      # name -> Popen
        self.killed = []     # services that did not end on SIGTERM when the stack stopped
        self.metrics = {}    # name -> port
        self.commands = {}   # name -> argv (to restart one)
        self.started_at = {}  # name -> monotonic time of its last start
        self.held = set()    # services stopped on purpose (kill()): the supervisor leaves them down
        self.recordings = [options.record] if options.record else []  # a restarted recorder starts a new file

    def scene_args(self):
        o = self.o
        a = ["--scene", o.scene, "--seed", str(o.seed), "--fps", str(o.fps), "--dome", o.dome,
             "--cameras", str(o.cameras), "--frames", str(o.frames or 200)]
        if o.people:
            a += ["--people", str(o.people)]
        if o.calibration:
            a += ["--calibration", o.calibration]
        if o.detector:
            a += ["--detector", o.detector]
        return a

    def bus_args(self, name, module):
        port = self.metrics[name] = free_port(taken={self.router_port, *self.metrics.values()})
        endpoint = self.remote_endpoint if module in REMOTE_SERVICES else self.endpoint
        # a peer listens for the other peers on loopback only (zenoh's default is every interface);
        # a client listens on nothing
        listen = ["--listen", "tcp/127.0.0.1:0"] if self.o.zenoh_mode == "peer" else []
        return ["--mode", self.o.zenoh_mode, "--connect", endpoint, *listen, "--prefix", self.o.prefix,
                "--metrics-port", str(port), "--metrics-host", self.o.metrics_host]

    def spawn(self, name, module, args):
        argv = [sys.executable, "-m", f"services.{module}"] + self.bus_args(name, module) + args
        if rt_priority(self.o) and module in REALTIME_SERVICES:
            argv += ["--rt-priority", str(rt_priority(self.o))]
        self.commands[name] = argv
        self.start(name)

    def start(self, name):
        log = open(self.log_dir / f"{name}.log", "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.held.discard(name)
        self.started_at[name] = time.monotonic()
        self.procs[name] = subprocess.Popen(self.commands[name], stdout=log, stderr=subprocess.STDOUT, env=env,
                                            cwd=Path(__file__).resolve().parents[2], start_new_session=True)
        log.close()

    def restart(self, name, count):
        """Start a service that died again, for the `count`th time: a recorder into a new file
        (session-1.mcap after session.mcap), so that what it wrote before is kept."""
        argv = self.commands[name]
        if name == "recorder" and "--out" in argv:
            first = Path(self.recordings[0])
            argv[argv.index("--out") + 1] = path = str(first.with_name(f"{first.stem}-{count}{first.suffix}"))
            self.recordings.append(path)
        self.start(name)

    def launch_recorder(self):
        o = self.o
        self.spawn("recorder", "recorder", self.scene_args() + (["--out", str(o.record)] if o.record else []) +
                   (["--live", "--live-port", str(o.live_port)] if o.live else []))

    def launch(self, learned):
        o = self.o
        scene = self.scene_args()
        self.spawn("fusion", "fusion", scene + ["--deadline-ms", str(o.fusion_deadline_ms)])
        detector = ["--detector", o.detector] if o.detector else []
        per_process = o.agents_per_process if o.onboard_backbone else o.cameras_per_backbone
        # a CNN's threads: the cores shared among the processes that run one
        threads = ["--backend-threads", str(max(1, (os.cpu_count() or 1) // -(-o.cameras // per_process)))]
        if not o.onboard_backbone:  # on board: learned policies only (validate)
            for name, cams in groups("backbone", o.cameras, o.cameras_per_backbone):
                self.spawn(name, "backbone", [a for c in cams for a in ("--camera", str(c))] + detector +
                           ["--backend", o.backend, "--tta", o.tta] + threads)
        if learned:
            path = self.policy.split("=", 1)[1]
            for name, ids in groups("agent", o.cameras, o.agents_per_process):
                self.spawn(name, "agent", scene + [a for i in ids for a in ("--agent", str(i))] + ["--policy", path]
                           + (["--backbone", o.backend, "--tta", o.tta] + threads if o.onboard_backbone else []))
        self.spawn("world", "world", scene + (["--images", "jpeg"] if o.images or needs_images(o.backend) else []))
        ticks = ["--ticks", str(o.frames)] if o.frames else []
        self.spawn("coordinator", "coordinator", scene + ticks + [
            "--policy", self.policy, "--rate", str(o.rate), "--ready-deadline-ms", str(o.ready_deadline_ms),
            "--plan-deadline-ms", str(o.plan_deadline_ms), "--round-start", o.round_start])

    def cpu_seconds(self):
        """{name: user + system CPU seconds} of every service process alive, and "up" (this process:
        the router and the monitor), read from /proc."""
        out = {"up": process_cpu_s(os.getpid())}
        for name, proc in self.procs.items():
            if proc.poll() is None:
                out[name] = process_cpu_s(proc.pid)
        return {name: cpu for name, cpu in out.items() if cpu is not None}

    def log_tail(self, name, lines):
        """The last `lines` lines of a service's log, a line repeated by each of its starts once."""
        tail = []
        for line in reversed((self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()):
            if line.strip() and line not in tail:
                tail.append(line)
            if len(tail) == lines:
                break
        return tail[::-1]

    def kill(self, name, sig=signal.SIGKILL, hold=True):
        """Send `sig` to a service and wait for its end; held (the default), it stays down until
        start(name), else the supervisor restarts it as it would any service that died."""
        if hold:
            self.held.add(name)
        self.procs[name].send_signal(sig)
        self.procs[name].wait(10)

    def scrape(self, name):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics[name]}/metrics", timeout=2) as r:
                return r.read().decode()
        except OSError:
            return ""

    def stop(self):
        """SIGTERM to every service, the recorder last so that it writes what they sent."""
        order = [n for n in self.procs if n != "recorder"], [n for n in self.procs if n == "recorder"]
        for names in order:
            for name in names:
                if self.procs[name].poll() is None:
                    self.procs[name].send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 10
            for name in names:
                try:
                    self.procs[name].wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:  # a service must end on SIGTERM: say so when it did not
                    self.procs[name].kill()
                    self.procs[name].wait()
                    self.killed.append(name)
                    sys.stderr.write(f"maopose: warning: service {name} did not stop within 10 s of SIGTERM and "
                                     f"was killed (log in {self.log_dir})\n")


def process_cpu_s(pid):
    """User + system CPU seconds of a process (/proc/PID/stat fields 14 and 15), or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_per_tick(at_first, at_end, ticks):
    """(ms per tick in all, {service: ms per tick}) between two Stack.cpu_seconds() samples; a
    process restarted between them counts from its restart."""
    by = {name: 1e3 * (at_end[name] - at_first.get(name, 0.0) if at_end[name] >= at_first.get(name, 0.0)
                       else at_end[name]) / max(ticks, 1) for name in at_end}
    return sum(by.values()), {name: round(ms, 3) for name, ms in sorted(by.items())}


def counter_total(text, name):
    """The sum over labels of the counter `name` in a /metrics page."""
    from prometheus_client.parser import text_string_to_metric_families
    total = 0.0
    for family in text_string_to_metric_families(text):
        if family.name == name:
            total += sum(s.value for s in family.samples if s.name.endswith("_total"))
    return total


def validate(options, policy):
    """Fail before starting anything on a bad scene, dome, camera count or checkpoint."""
    from .dome import from_spec
    from .policy.planner import make_planner
    from .world.scenes import make_people
    from .world.video import folder_of

    dome = from_spec(options.dome, options.calibration)
    dome.check_cameras(options.cameras)
    folder = folder_of(options.scene)
    if folder:  # recorded cameras: every viewpoint must have its video
        folder.check_videos(dome.names)
    make_people(options.scene, 2, options.fps, options.people, options.seed)
    if options.rate < 0:
        raise InputError(f"--rate {options.rate}: expected ticks per second >= 0 (0: free-running)")
    if options.log_dir and Path(options.log_dir).exists() and not Path(options.log_dir).is_dir():
        raise InputError(f"--log-dir {options.log_dir}: exists and is not a directory")
    check_writable("--record", options.record)
    if options.cameras_per_backbone < 1:
        raise InputError(f"--cameras-per-backbone {options.cameras_per_backbone}: expected at least 1")
    if options.agents_per_process < 1:
        raise InputError(f"--agents-per-process {options.agents_per_process}: expected at least 1")
    if options.zenoh_mode not in ("peer", "client"):
        raise InputError(f"--zenoh-mode {options.zenoh_mode!r}: expected peer or client")
    if options.link_delay_ms is not None:
        if not 0 <= options.link_delay_ms <= 1000:
            raise InputError(f"--link-delay-ms {options.link_delay_ms}: expected 0 to 1000 ms")
        if options.zenoh_mode != "client":  # peers learn each other's addresses and dial past the link
            raise InputError("--link-delay-ms: needs --zenoh-mode client (peers would connect to each other "
                             "directly, around the delayed link between the routers)")
    if options.frames is not None and options.frames < 1:
        raise InputError(f"--frames {options.frames}: expected at least 1")
    if options.seconds is not None and not options.seconds > 0:
        raise InputError(f"--seconds {options.seconds}: expected a duration above 0")
    check_backend(options.backend)
    check_realtime(rt_priority(options))
    planner = make_planner(policy)
    if hasattr(planner, "check"):
        planner.check(dome, options.cameras)
    learned = planner.plans_in_agents
    if options.onboard_backbone and not learned:
        raise InputError(f"--onboard-backbone: policy {policy} plans in the coordinator, with no agent process to "
                         "run a backbone in (it takes maopose=PATH)")
    return dome, learned


def run(options, status=None, stop=None, on_start=None, notice=None):
    """Run the stack until --frames ticks, --seconds after the first tick, or `stop` is set.
    Returns (summary, stack); `on_start(stack, monitor)` is called once the processes are up,
    `status(line)` about once a second and `notice(line)` when a service is restarted."""
    from .dome import from_spec
    from .world.video import calibration_for

    options.calibration = calibration_for(options.scene, options.calibration)
    policy = options.policy or default_policy(options.cameras, from_spec(options.dome, options.calibration))
    if options.layout not in LAYOUTS:
        raise InputError(f"--layout {options.layout!r}: expected one of {', '.join(LAYOUTS)}")
    if options.layout != "custom" and policy.startswith("maopose="):
        one = options.layout == "one-process" or (options.layout == "auto" and fits_one_process(options.cameras))
        options.agents_per_process = options.cameras if one else 1
        options.cameras_per_backbone, options.onboard_backbone = 1, one
    dome, learned = validate(options, policy)
    with cpus_awake(options.low_latency):
        return _run(options, policy, dome, learned, status, stop, on_start, notice)


def _run(options, policy, dome, learned, status, stop, on_start, notice):
    from .plumbing.bus import Bus

    command_started = time.monotonic()
    stack = Stack(options, policy)
    stack.metrics["up"] = free_port(taken={stack.router_port})  # its own: the restarts it made
    args = SimpleNamespace(log_level="WARNING", prefix=options.prefix, metrics_port=stack.metrics["up"],
                           metrics_host=options.metrics_host, mode="router", connect="", listen=stack.endpoint,
                           zenoh_config=None)
    bus = Bus("up", 0, args, tx_queue=16)  # the router forwards every burst of every service
    monitor = Monitor(bus, expected_tokens=2 + options.cameras * (2 if learned else 1), rate_hz=options.rate,
                      agents=learned)

    def say(text):
        with open(stack.log_dir / "up.log", "a") as log:
            log.write(f"{time.strftime('%H:%M:%S')} {text}\n")
        if notice:
            notice(text)

    supervisor = Supervisor(stack, bus.telemetry, say)
    stop = stop or threading.Event()
    link = remote_router = None
    try:
        if options.link_delay_ms is not None:
            link, remote_router = second_host(stack, options.link_delay_ms)
        if options.record or options.live:  # the recorder first, so that the file holds every tick
            recorder_up = threading.Event()
            bus.watch_alive("recorder", lambda ident, present: present and recorder_up.set())
            stack.launch_recorder()
            if not recorder_up.wait(60):
                raise InputError(f"the recorder did not start within 60 s (logs in {stack.log_dir})")
        stack.launch(learned)
        if on_start:
            on_start(stack, monitor)
        last_status, committed_at, cpu_at_first, ticks_at_first = 0.0, None, None, 0
        started = time.monotonic()
        while not stop.is_set():
            time.sleep(0.05)
            supervisor.check()
            if cpu_at_first is None and monitor.ticks():  # the start's CPU ends, the ticking's begins
                cpu_at_first, ticks_at_first = stack.cpu_seconds(), monitor.ticks()
            if monitor.first_tick_at is None and time.monotonic() - started > 120:
                raise InputError(f"no tick within 120 s of starting (logs in {stack.log_dir})")
            last_commit = monitor.last_commit_at()
            if last_commit and time.monotonic() - last_commit > STALL_S and not \
                    (options.frames and monitor.ticks() >= options.frames):
                raise InputError(f"no commit for {STALL_S:.0f} s after tick {monitor.ticks() - 1}: the stack is stuck "
                                 f"(logs in {stack.log_dir})")
            if options.frames and monitor.ticks() >= options.frames:
                committed_at = committed_at or time.monotonic()
                # every 3D pose is in, or some never came (a fusion fault): do not wait for ever
                if len(monitor.evals) >= options.frames or time.monotonic() - committed_at > 3:
                    break
            if options.seconds and monitor.first_tick_at and \
                    time.monotonic() - monitor.first_tick_at >= options.seconds:
                break
            if status and time.monotonic() - last_status >= 1.0:
                status(monitor.status_line())
                last_status = time.monotonic()
        cpu_at_end, ticks_at_end = stack.cpu_seconds(), monitor.ticks()
        summary = monitor.summary(dome)
        summary["policy"] = policy
        if cpu_at_first is not None:
            summary["startup_cpu_s"] = round(sum(cpu_at_first.values()), 3)
            summary["first_tick_s"] = round(monitor.first_commit_at - command_started, 3)
            summary["cpu_ms_per_tick"], summary["cpu_ms_per_tick_by_service"] = \
                cpu_per_tick(cpu_at_first, cpu_at_end, ticks_at_end - ticks_at_first)
        summary["restarts"] = dict(supervisor.restarts)
        if options.record:
            summary["recordings"] = list(stack.recordings)
        pages = [stack.scrape(n) for n in stack.procs]
        summary["bad_messages"] = sum(counter_total(page, "maopose_bad_messages") for page in pages)
        # views that came after fusion had fused their tick without them (its deadline passed)
        summary["late_messages"] = sum(counter_total(page, "maopose_late_messages") for page in pages)
        summary["metrics"] = {n: f"http://127.0.0.1:{p}/metrics" for n, p in stack.metrics.items()}
        summary["logs"] = str(stack.log_dir)
        if link is not None:
            held_s = link.held()
            summary["link"] = {"delay_ms": options.link_delay_ms, "chunks": len(held_s),
                               "held_ms": percentiles_ms(held_s)}
        return summary, stack
    finally:
        stack.stop()
        if remote_router:
            remote_router.close()
            link.close()
        bus.close()


def second_host(stack, delay_ms):
    """DEPLOY.md's host B on this machine: a router of its own, linked to this process's through a
    DelayLine; the services in REMOTE_SERVICES connect to it."""
    import zenoh

    from .plumbing.bus import zenoh_config
    from .plumbing.link import DelayLine

    line = DelayLine(("127.0.0.1", stack.router_port), delay_ms)
    port = free_port(taken={stack.router_port, line.port})
    router = zenoh.open(zenoh_config("router", connect=f"tcp/127.0.0.1:{line.port}", listen=f"tcp/127.0.0.1:{port}",
                                     tx_queue=16))
    stack.remote_endpoint = f"tcp/127.0.0.1:{port}"
    return line, router


def check_parity(options, summary):
    """Run the same scene, seed, policy and frames in process (`maopose eval`'s run_episode) and
    compare camera paths and MPJPE with the distributed run."""
    from .evaluate import EvalSettings, make_world, run_episode
    from .policy.planner import make_planner
    from .world.detector import DetectorConfig

    settings = EvalSettings(scene=options.scene, cameras=(options.cameras,), frames=options.frames, seeds=1,
                            seed_base=options.seed, fps=options.fps, people=options.people, dome=options.dome,
                            calibration=options.calibration, detector=DetectorConfig.from_overrides(options.detector))
    world = make_world(settings, options.seed)
    episode = run_episode(world, make_planner(summary["policy"]), options.cameras, options.seed)
    # a recorded scene may be shorter than --frames: the stack then plays it back and forth, the
    # in-process run once, and the ticks they share are its frames
    frames = len(episode.viewpoints)
    paths = np.array(summary["paths"])[:frames]
    distributed = np.array(summary["mpjpe_mm_per_tick"])[:frames]
    same_paths = paths.shape == episode.viewpoints.shape and bool((paths == episode.viewpoints).all())
    diff = float(np.max(np.abs(distributed - episode.mpjpe_mm))) if distributed.shape == episode.mpjpe_mm.shape \
        else float("inf")
    return {"frames": frames, "paths_equal": same_paths, "max_abs_mpjpe_diff_mm": diff,
            "mpjpe_mm_in_process": float(episode.mpjpe_mm.mean()),
            "mpjpe_mm_distributed": summary["mpjpe_mm"]}


def write_json(path, summary):
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
        f.write("\n")
