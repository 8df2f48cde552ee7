"""The child processes of a run: their ports, their start and restart, their stop, their CPU time
and their metrics pages."""

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from ..backbones import needs_images
from ..errors import InputError
from .options import rt_priority

ROOT = Path(__file__).resolve().parents[3]
# --low-latency: the services a tick's commit waits for run under SCHED_FIFO (plumbing/realtime.py); fusion
# and the recorder, which the commit does not wait for, stay under the normal scheduler (making
# fusion real-time too measured worse: it then competes with the agents)
REALTIME_SERVICES = ("world", "backbone", "agent", "coordinator")
# with --link-delay-ms, DEPLOY.md's host B: these join the second router (the rest stay with the rig)
REMOTE_SERVICES = ("backbone", "agent")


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
        if options.secure:  # TLS: the name a client checks the router's certificate against
            self.endpoint = f"tls/localhost:{self.router_port}"
        self.listen_endpoint = self.endpoint.replace("localhost", "127.0.0.1")
        self.remote_endpoint = self.endpoint  # the second host's router, with --link-delay-ms
        self.procs = {}      # name -> Popen
        self.killed = []     # services that did not end on SIGTERM when the stack stopped
        self.metrics = {}    # name -> port
        self.commands = {}   # name -> argv (to restart one)
        self.started_at = {}  # name -> monotonic time of its last start
        self.held = set()    # services stopped on purpose (kill()): the supervisor leaves them down
        # start() and kill() may come from another thread than the supervisor's check(): under this lock
        # the supervisor never sees a dead process that is no longer held before its successor is in procs
        self.lock = threading.RLock()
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
        if o.world != "dome":
            a += ["--world", o.world] + (["--drones", o.drones] if o.drones else [])
        return a

    def bus_args(self, name, module):
        port = self.metrics[name] = free_port(taken={self.router_port, *self.metrics.values()})
        endpoint = self.remote_endpoint if module in REMOTE_SERVICES else self.endpoint
        # a peer listens for the other peers on loopback only (zenoh's default is every interface);
        # a client listens on nothing; on a secure bus every service is a client with its certificate
        mode = "client" if self.o.secure else self.o.zenoh_mode
        listen = ["--listen", "tcp/127.0.0.1:0"] if mode == "peer" else []
        secure = ["--secure", self.o.secure, "--identity", name] if self.o.secure else []
        return ["--mode", mode, "--connect", endpoint, *listen, "--prefix", self.o.prefix,
                "--metrics-port", str(port), "--metrics-host", self.o.metrics_host, *secure]

    def access(self):
        """The router's access control on a secure bus (None otherwise): every identity of the rig's
        layouts may put on its own keys only."""
        if not self.o.secure:
            return None
        from ..plumbing.keys import Keys
        from ..plumbing.security import acl, identities
        return acl(identities(self.o.cameras), Keys(self.o.prefix), onboard_backbones=self.o.onboard_backbone)

    def spawn(self, name, module, args):
        argv = [sys.executable, "-m", f"services.{module}"] + self.bus_args(name, module) + args
        if rt_priority(self.o) and module in REALTIME_SERVICES:
            argv += ["--rt-priority", str(rt_priority(self.o))]
        self.commands[name] = argv
        self.start(name)

    def start(self, name):
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "MAOPOSE_PARENT_PID": str(os.getpid())}  # ends with us
        with self.lock, open(self.log_dir / f"{name}.log", "ab") as log:
            self.started_at[name] = time.monotonic()
            self.procs[name] = subprocess.Popen(self.commands[name], stdout=log, stderr=subprocess.STDOUT, env=env,
                                                cwd=ROOT, start_new_session=True)
            self.held.discard(name)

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
        # the drones' world waits for fusion's estimate of the last tick as long as fusion may take
        follow = ["--follow-wait-ms", str(o.fusion_deadline_ms + 20)] if o.world == "drones" and not o.rate else []
        # the world keeps its table of exposures in the user's cache folder: a later run of the scene
        # and a restarted world read it there instead of computing it again
        self.spawn("world", "world", scene + (["--images", "jpeg"] if o.images or needs_images(o.backend) else [])
                   + follow)
        ticks = ["--ticks", str(o.frames)] if o.frames else []
        self.spawn("coordinator", "coordinator", scene + ticks + [
            "--policy", self.policy, "--rate", str(o.rate), "--ready-deadline-ms", str(o.ready_deadline_ms),
            "--plan-deadline-ms", str(o.plan_deadline_ms), "--round-start", o.round_start]
            + (["--backbones-on-board"] if o.onboard_backbone and learned else []))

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
        with self.lock:
            if hold:
                self.held.add(name)
            proc = self.procs[name]
            proc.send_signal(sig)
        proc.wait(10)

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
