"""`maopose up`: the whole stack as local processes on loopback zenoh.

This process opens a zenoh router on a free loopback port (no zenohd needed) and watches the bus;
world, backbones and agents (for a learned policy; one process per camera unless
--cameras-per-backbone / --agents-per-process say more), coordinator and fusion run as
`python -m services.<name>` children, connected to it as peers (or clients). Each serves its
Prometheus metrics on its own port.

Every `maopose` command's parser imports this package (`up`'s and `bench`'s flags come from
StackOptions), so what a run needs (zenoh, the planners, the in-process evaluation) is imported
inside the functions that run it.
"""

import json
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..backbones import check_backend
from ..errors import InputError, check_writable
from ..monitor import Monitor
from ..plumbing.realtime import check_realtime, cpus_awake
from ..supervisor import Supervisor
from ..timing import percentiles_ms
from .options import (CHOICES, LAYOUTS, RT_PRIORITY, StackOptions, default_policy, fits_one_process,
                      layout_line, rt_priority)
from .processes import Stack, counter_total, cpu_per_tick, free_port

__all__ = ["CHOICES", "RT_PRIORITY", "StackOptions", "check_parity", "default_policy", "free_port", "layout_line",
           "rt_priority", "run", "write_json"]
STALL_S = 10.0  # no commit for this long: a run is stuck, not slow


def rig_dome(options):
    """The viewpoints the rig's planners choose among: the dome's, or the drones' virtual dome."""
    if options.world == "drones":
        from ..world.drones import DroneConfig, virtual_dome

        return virtual_dome(DroneConfig.from_overrides(options.drones))
    from ..dome import from_spec

    return from_spec(options.dome, options.calibration)


def validate(options, policy):
    """Fail before starting anything on a bad scene, dome, camera count or checkpoint."""
    from ..policy.planner import make_planner
    from ..world.scenes import make_people
    from ..world.video import folder_of

    dome = rig_dome(options)
    dome.check_cameras(options.cameras)
    folder = folder_of(options.scene)
    if folder:  # recorded cameras: every viewpoint must have its video
        folder.check_videos(dome.names)
    people = make_people(options.scene, 2, options.fps, options.people, options.seed)
    if options.world == "drones":
        from ..world.drones import DroneConfig
        DroneConfig.from_overrides(options.drones).check(options.cameras, people.count)
        if options.backend != "sim" or options.images:
            raise InputError("--world drones: the drones' world has the sim backbone only (no renderer for open "
                             "space yet); leave out --backend and --images")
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
    if options.secure:
        from ..plumbing.security import check_secure_dir, identities
        check_secure_dir(options.secure, identities(options.cameras))
        if options.link_delay_ms is not None:
            raise InputError("--secure with --link-delay-ms: the delayed second host is not run secure; "
                             "leave one of them out")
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
    planner = make_planner(policy, options.world)
    if planner.anchor != "target":
        raise InputError(f"--policy {policy} --world drones: the stack runs the drones on the virtual dome "
                         "(follow, random, anglespread, greedy, maopose=PATH); the fixed rigs run in maopose eval")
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
    from ..world.video import calibration_for

    options.calibration = calibration_for(options.scene, options.calibration)
    policy = options.policy or default_policy(options.cameras, rig_dome(options), options.world)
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
    from ..plumbing.bus import Bus

    command_started = time.monotonic()
    stack = Stack(options, policy)
    stack.metrics["up"] = free_port(taken={stack.router_port})  # its own: the restarts it made
    args = SimpleNamespace(log_level="WARNING", prefix=options.prefix, metrics_port=stack.metrics["up"],
                           metrics_host=options.metrics_host, mode="router", connect="", listen=stack.listen_endpoint,
                           zenoh_config=None, secure=options.secure, identity="router", access=stack.access())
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
            summary["startup_cpu_s_by_service"] = {name: round(s, 3) for name, s in sorted(cpu_at_first.items())}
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

    from ..plumbing.bus import zenoh_config
    from ..plumbing.link import DelayLine

    line = DelayLine(("127.0.0.1", stack.router_port), delay_ms)
    port = free_port(taken={stack.router_port, line.port})
    router = zenoh.open(zenoh_config("router", connect=f"tcp/127.0.0.1:{line.port}", listen=f"tcp/127.0.0.1:{port}",
                                     tx_queue=16))
    stack.remote_endpoint = f"tcp/127.0.0.1:{port}"
    return line, router


def check_parity(options, summary):
    """Run the same scene, seed, policy and frames in process (`maopose eval`'s run_episode) and
    compare camera paths and MPJPE with the distributed run."""
    from ..evaluate import EvalSettings, make_world, run_episode
    from ..policy.planner import make_planner
    from ..world.detector import DetectorConfig
    from ..world.drones import DroneConfig

    settings = EvalSettings(scene=options.scene, cameras=(options.cameras,), frames=options.frames, seeds=1,
                            seed_base=options.seed, fps=options.fps, people=options.people, dome=options.dome,
                            calibration=options.calibration, detector=DetectorConfig.from_overrides(options.detector),
                            world=options.world, drones=DroneConfig.from_overrides(options.drones))
    world = make_world(settings, options.seed)
    episode = run_episode(world, make_planner(summary["policy"], options.world), options.cameras, options.seed)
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
