"""The coordinator: the tick clock, Consensus in ID order over zenoh queries, one commit per tick.

Learned agents plan in their own services: the coordinator asks each in turn, with the plans so far
and a deadline; an agent that is late, dead (no liveliness token) or answers garbage holds its
position, which is counted; a tick nothing answers (every camera cut off) is committed again once,
then as lost, every camera holding, and the clock goes on. By default the round starts once every
live agent has encoded its feature (its `ready` is in): on two cores, a round run beside the last
encodings waits for a core at every hop. Policies that plan jointly (the baselines, ACTOR) run
here, through the same Planner the in-process `maopose eval` uses.
"""

import threading
import time

import numpy as np

from maopose.plumbing import schema
from maopose.plumbing.bus import Bus, now_ns, run_service, stop_event
from maopose.fusion.reconstruct import FusionConfig, Reconstructor
from maopose.plumbing.node import parser, scene_frame, world_of
from maopose.policy.consensus_bus import Readiness, ask_round, warn_at_most_every_10_s
from maopose.policy.planner import ActorPlanner, make_planner
from maopose.plumbing.settings import DEFAULT_PLAN_DEADLINE_MS, DEFAULT_RATE_HZ, DEFAULT_READY_DEADLINE_MS, env


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--policy", default=env("POLICY", "random"),
                   help="random | anglespread | greedy | greedy-expected | fixed | fixed=V,V,... | "
                        "actor=PATH (planned here) | maopose=PATH (agents)")
    p.add_argument("--rate", type=float, default=env("RATE", DEFAULT_RATE_HZ, float),
                   help="ticks per second; 0 free-running")
    p.add_argument("--ticks", type=int, default=env("TICKS", 0, int), help="stop after this many ticks (0: never)")
    p.add_argument("--ready-deadline-ms", type=float,
                   default=env("READY_DEADLINE_MS", DEFAULT_READY_DEADLINE_MS, float),
                   help="how long after capture to wait for the agents' features")
    p.add_argument("--plan-deadline-ms", type=float, default=env("PLAN_DEADLINE_MS", DEFAULT_PLAN_DEADLINE_MS, float),
                   help="how long one agent may take to answer its plan query")
    p.add_argument("--round-start", default=env("ROUND_START", "ready"), choices=("ready", "slot"),
                   help="ready: start Consensus when every live agent's `ready` is in (a shorter round); slot: "
                        "ask agent 0 at the clock's slot, each agent answering once its feature is in (the "
                        "round overlaps the encodings: a sooner commit, a longer round)")
    p.add_argument("--startup-timeout-s", type=float, default=env("STARTUP_TIMEOUT_S", 60.0, float),
                   help="how long to wait for every service before the first tick")
    args = p.parse_args(argv)

    planner = make_planner(args.policy, args.world)
    learned = planner.plans_in_agents
    # planners that look through every viewpoint of a tick (Greedy, ACTOR) keep them for the tick
    world = world_of(args, cache=planner.uses_truth or isinstance(planner, ActorPlanner))
    if hasattr(planner, "check"):
        planner.check(world.dome, args.cameras)
    planner.reset(world, args.cameras, np.random.default_rng([args.seed, 1]))
    recon = Reconstructor(FusionConfig(), args.fps)  # Greedy reads what fusion would hold; it reads the truth anyway

    bus = Bus("coordinator", 0, args)
    stop = stop_event()
    N = args.cameras
    for i in range(N):  # every agent's series exists from the start, at 0
        bus.telemetry.fallback.labels(agent=str(i))
    readiness = Readiness()
    alive = {"agent": set(), "backbone": set(), "world": set(), "fusion": set(), "camera": set()}
    lock = threading.Lock()

    def watcher(service):
        def on_change(ident, present):
            with lock:
                (alive[service].add if present else alive[service].discard)(ident)
            bus.log.info("%s %s %s", service, ident, "joined" if present else "left")
        return on_change

    for service in alive:
        bus.watch_alive(service, watcher(service))
    # backbones' 2D poses mark a tick as captured: joint planners wait for them, and they date a
    # tick no agent answered for
    bus.subscribe(bus.keys.pose2d(), "pose2d", lambda k, m: readiness.mark(m["tick"], m["camera"], m["capture_ns"]))
    agents_ready = Readiness()  # whose feature is encoded for which tick (--round-start ready)
    if learned and args.round_start == "ready":
        bus.subscribe(bus.keys.ready(), "ready", lambda k, m: agents_ready.mark(m["tick"], m["agent"], m["capture_ns"]))

    def live(service):
        with lock:
            return {int(i) for i in alive[service] if str(i).isdigit()}

    # who must be up before the first tick: every camera's backbone (a frame put before its backbone
    # subscribed is lost: a CNN's takes seconds to load) and, for learned agents, every agent
    needed = ("backbone", "agent") if learned else ("backbone",)
    start_wait = time.monotonic()
    while not stop.is_set() and time.monotonic() - start_wait < args.startup_timeout_s:
        frames_come = alive["world"] or live("camera") >= set(range(N))  # the world, or a real camera each
        if frames_come and alive["fusion"] and all(live(n) >= set(range(N)) for n in needed):
            break
        time.sleep(0.05)
    bus.log.info("starting: %s; %s", args.policy, ", ".join(f"{len(live(n))} live {n}s" for n in needed))

    period_s = 1.0 / args.rate if args.rate > 0 else 0.0
    budget_s = period_s or 0.1
    resumed = resume_point(bus, N)  # a run in progress (this coordinator restarted): its tick and cameras
    tick, repeated = resumed[0] if resumed else 0, False
    current = np.asarray(resumed[1] if resumed else planner.select(0, None, recon))
    slot0 = now_ns() + 20_000_000 - int(tick * period_s * 1e9)
    last_commit = dict(tick=tick - 1, capture_ns=slot0, targets=[int(v) for v in current], fallbacks=[],
                       next_capture_ns=slot0, commit_ns=now_ns(), consensus_s=0.0, plan_s=np.zeros(N),
                       encode_s=np.zeros(N), deadline_missed=False, last=False)
    if resumed:  # the world has the last commit: the first is this tick's
        bus.log.info("resuming the run at tick %d, the cameras at %s", tick, list(current))
    else:
        bus.put(bus.keys.commit, "commit", **last_commit)
    while not stop.is_set():
        slot_ns = slot0 + int(tick * period_s * 1e9) if period_s else last_commit["commit_ns"]
        if stop.wait(max(0.0, (slot_ns - now_ns()) / 1e9)):
            break
        features_due_ns = max(slot_ns, now_ns()) + int(args.ready_deadline_ms * 1e6)
        plan_s, encode_s, fallbacks = np.zeros(N), np.zeros(N), []
        start = time.perf_counter()
        if learned:
            if args.round_start == "ready":
                agents_ready.wait(tick, lambda: live("agent") & set(range(N)),
                                  time.monotonic() + (features_due_ns - now_ns()) / 1e9, stop)
                start = time.perf_counter()
            result = ask_round(bus, tick, current, live("agent"), world.dome.size, features_due_ns,
                               args.plan_deadline_ms)
            targets, plan_s, encode_s, fallbacks = result.targets, result.plan_s, result.encode_s, result.fallbacks
            start += result.waited_s  # the round's own time: not the agents' waits for their features
            capture_ns = result.capture_ns or readiness.capture_time(tick)
        else:
            ready, capture_ns = readiness.wait(tick, lambda: live("backbone") & set(range(N)),
                                               time.monotonic() + (features_due_ns - now_ns()) / 1e9, stop)
            start = time.perf_counter()
            if capture_ns is not None:
                if planner.uses_truth:  # the oracle's own reconstruction, as `maopose eval` keeps it
                    obs = world.observe(scene_frame(tick, world.frames), current)
                    recon.update(world.cameras(scene_frame(tick, world.frames), current), obs.detections)
                targets = np.asarray(planner.select(scene_frame(tick + 1, world.frames), current, recon))
                world.forget()
        if stop.is_set():
            break
        lost = capture_ns is None
        # nothing came for this tick (the world missed the commit?): say it again; for the first tick
        # until it comes (a run starts with its first frame), for a later one once
        if lost and (not repeated or tick == 0):
            warn_at_most_every_10_s(bus.log, "repeat", "nothing arrived for tick %d; repeating the commit", tick)
            bus.put(bus.keys.commit, "commit", **{**last_commit, "next_capture_ns": 0})
            repeated = True
            continue
        if lost:  # nothing again (every camera cut off): the tick is lost, every camera holds, the clock goes on
            warn_at_most_every_10_s(bus.log, "lost", "nothing arrived for tick %d again; every camera holds", tick)
            targets, fallbacks, capture_ns = current, list(range(N)), slot_ns  # when it was due
            if period_s:  # the next slot a period from now, not a burst of the slots missed
                slot0 = now_ns() + int(period_s * 1e9) - int((tick + 1) * period_s * 1e9)
        consensus_s = time.perf_counter() - start
        commit_ns = now_ns()
        missed = repeated or (commit_ns - capture_ns) / 1e9 > budget_s
        repeated = False
        if missed:
            bus.telemetry.deadline_miss.inc()
        for i in fallbacks:
            bus.telemetry.fallback.labels(agent=str(i)).inc()
        bus.telemetry.observe_stage("consensus", consensus_s)
        bus.telemetry.ticks.inc()
        bus.telemetry.end_to_end.labels(path="capture_to_commit").observe((commit_ns - capture_ns) / 1e9)
        last = args.ticks > 0 and tick >= args.ticks - 1
        next_ns = slot0 + int((tick + 1) * period_s * 1e9) if period_s else 0
        last_commit = dict(tick=tick, capture_ns=capture_ns, targets=[int(v) for v in targets], fallbacks=fallbacks,
                           next_capture_ns=next_ns, commit_ns=commit_ns, consensus_s=consensus_s, plan_s=plan_s,
                           encode_s=encode_s, deadline_missed=bool(missed), last=last)
        bus.put(bus.keys.commit, "commit", **last_commit)
        current = np.asarray(targets)
        tick += 1
        if last:
            bus.log.info("committed %d ticks; done", tick)
            stop.wait()
    bus.close()


def resume_point(bus, cameras):
    """(the tick to plan, the cameras' viewpoints) of a run the world is in, or None at a run's start."""
    reply = bus.ask(bus.keys.world_state, schema.encode("state_request"), timeout_s=1.0)
    if reply is None or reply.ok is None:
        return None
    state = bus.decode(bus.keys.world_state, "world_state", reply.ok.payload.to_bytes())
    if state is None or state["tick"] < 0 or len(state["targets"]) != cameras:
        return None
    return state["tick"], state["targets"]


if __name__ == "__main__":
    run_service(main)
