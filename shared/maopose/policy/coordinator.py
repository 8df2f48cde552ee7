"""The coordinator's tick loop: the clock, one Consensus round (or a joint planner) per tick, and
one commit per tick, with what happens when nothing comes.

Learned agents plan in their own services: the round asks each in turn (policy/consensus_bus.py);
an agent that is late, dead or answers garbage holds its position. A tick nothing arrives for (the
world missed the commit?) is committed again, until it comes for the first tick and once for a later
one; if nothing comes again (every camera cut off) the tick is lost, every camera holds, and the
clock goes on. Joint planners (the baselines, ACTOR) run here through the same Planner `maopose
eval` uses.
"""

import threading
import time
from dataclasses import dataclass

import numpy as np

from ..fusion.reconstruct import FusionConfig, Reconstructor
from ..plumbing import schema
from ..plumbing.bus import now_ns
from ..plumbing.node import scene_frame
from .consensus_bus import FusedPeople, Readiness, ask_round, warn_at_most_every_10_s


@dataclass
class TickTiming:
    rate_hz: float              # ticks per second; 0 free-running
    ready_deadline_ms: float    # how long after its slot a tick waits for the agents' features
    plan_deadline_ms: float     # how long one agent may take to answer its plan query
    round_start: str            # "ready": ask once every live agent is ready; "slot": at the clock's slot
    ticks: int = 0              # stop after this many (0: never)
    # the agents run their cameras' backbones: a tick's `ready` comes from the process of its pose2d
    backbones_on_board: bool = False


class Coordinator:
    """What the coordinator service runs: who is alive, who is ready for which tick, and the ticks."""

    def __init__(self, bus, planner, world, cameras, fps, timing):
        self.bus, self.planner, self.world, self.N, self.timing = bus, planner, world, cameras, timing
        self.learned = planner.plans_in_agents
        self.recon = Reconstructor(FusionConfig(), fps)  # Greedy reads what fusion would hold; it reads the truth
        for i in range(cameras):  # every agent's series exists from the start, at 0
            bus.telemetry.fallback.labels(agent=str(i))
        self.alive = {"agent": set(), "backbone": set(), "world": set(), "fusion": set(), "camera": set()}
        self.lock = threading.Lock()
        for service in self.alive:
            bus.watch_alive(service, self._watcher(service))
        # backbones' 2D poses mark a tick as captured: joint planners wait for them, and they date a
        # tick no agent answered for. Agents that carry their backbones date it by their `ready` (sent
        # by the process that sent its pose2d): the coordinator then reads none of a tick's pose2d.
        self.agents_ready = Readiness()  # whose feature is encoded for which tick (round start "ready")
        if self.learned and timing.round_start == "ready" and timing.backbones_on_board:
            self.captured = self.agents_ready
        else:
            self.captured = Readiness()
            bus.subscribe(bus.keys.pose2d(), "pose2d", lambda k, m: self.captured.mark(m["tick"], m["camera"],
                                                                                       m["capture_ns"]))
        if self.learned and timing.round_start == "ready":
            bus.subscribe(bus.keys.ready(), "ready", self._on_ready)
        # agents of the fused state read the tick's fused people, carried in the plan queries
        self.fused = FusedPeople() if self.learned and planner.camera_agents_fused else None
        if self.fused is not None:
            bus.subscribe(bus.keys.pose3d, "pose3d", lambda k, m: self.fused.mark(m["tick"], m["people"]))

    def _on_ready(self, key, m):
        for agent in m["agents"] or [m["agent"]]:
            self.agents_ready.mark(m["tick"], agent, m["capture_ns"])

    def _watcher(self, service):
        def on_change(ident, present):
            with self.lock:
                (self.alive[service].add if present else self.alive[service].discard)(ident)
            self.bus.log.info("%s %s %s", service, ident, "joined" if present else "left")
        return on_change

    def live(self, service):
        with self.lock:
            return {int(i) for i in self.alive[service] if str(i).isdigit()}

    def wait_for_services(self, timeout_s, stop):
        """Until every service the first tick needs is up: the world (or a real camera each), fusion,
        every camera's backbone (a frame put before its backbone subscribed is lost: a CNN's takes
        seconds to load) and, for learned agents, every agent."""
        needed = ("backbone", "agent") if self.learned else ("backbone",)
        every = set(range(self.N))
        start = time.monotonic()
        while not stop.is_set() and time.monotonic() - start < timeout_s:
            frames_come = self.alive["world"] or self.live("camera") >= every
            if frames_come and self.alive["fusion"] and all(self.live(n) >= every for n in needed):
                break
            time.sleep(0.05)
        return {n: len(self.live(n)) for n in needed}

    def plan(self, tick, current, features_due_ns, stop):
        """(targets, capture_ns or None, plan_s, encode_s, fallbacks, round start) of one tick."""
        N, timing = self.N, self.timing
        plan_s, encode_s, fallbacks, targets = np.zeros(N), np.zeros(N), [], current
        start = time.perf_counter()
        if self.learned:
            if timing.round_start == "ready":
                self.agents_ready.wait(tick, lambda: self.live("agent") & set(range(N)),
                                       time.monotonic() + (features_due_ns - now_ns()) / 1e9, stop)
                start = time.perf_counter()
            people = None
            if self.fused is not None:  # fusion of this tick runs beside the agents' encoding
                people = self.fused.wait(tick, time.monotonic() + (features_due_ns - now_ns()) / 1e9, stop)
                if people is None:
                    warn_at_most_every_10_s(self.bus.log, "fused", "tick %d: no fused people by the deadline; the "
                                            "agents plan on the last they had", tick)
            result = ask_round(self.bus, tick, current, self.live("agent"), self.world.dome.size, features_due_ns,
                               timing.plan_deadline_ms, people)
            targets, plan_s, encode_s, fallbacks = result.targets, result.plan_s, result.encode_s, result.fallbacks
            start += result.waited_s  # the round's own time: not the agents' waits for their features
            captured_ns = self.captured.capture_time(tick)  # asked every tick: it forgets the older ones
            return targets, result.capture_ns or captured_ns, plan_s, encode_s, fallbacks, start
        _, capture_ns = self.captured.wait(tick, lambda: self.live("backbone") & set(range(N)),
                                           time.monotonic() + (features_due_ns - now_ns()) / 1e9, stop)
        start = time.perf_counter()
        if capture_ns is not None:
            world, frames = self.world, self.world.frames
            if self.planner.uses_truth:  # the oracle's own reconstruction, as `maopose eval` keeps it
                obs = world.observe(scene_frame(tick, frames), current)
                self.recon.update(world.cameras(scene_frame(tick, frames), current), obs.detections)
            targets = np.asarray(self.planner.select(scene_frame(tick + 1, frames), current, self.recon))
            world.forget()
        return targets, capture_ns, plan_s, encode_s, fallbacks, start

    def run(self, stop):
        """Tick until `stop` (or the last of `ticks`), from where the world is if a run is under way."""
        bus, N, timing = self.bus, self.N, self.timing
        period_s = 1.0 / timing.rate_hz if timing.rate_hz > 0 else 0.0
        budget_s = period_s or 0.1
        resumed = resume_point(bus, N)  # a run in progress (this coordinator restarted): its tick and cameras
        tick, repeated = resumed[0] if resumed else 0, False
        current = np.asarray(resumed[1] if resumed else self.planner.select(0, None, self.recon))
        # the first slot a period ahead (20 ms at least): the world has that long to expose its first
        # frames, as it has for every later tick (rendered images took 50-70 ms the first time)
        slot0 = now_ns() + int(max(0.02, period_s) * 1e9) - int(tick * period_s * 1e9)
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
            features_due_ns = max(slot_ns, now_ns()) + int(timing.ready_deadline_ms * 1e6)
            targets, capture_ns, plan_s, encode_s, fallbacks, start = self.plan(tick, current, features_due_ns, stop)
            if stop.is_set():
                break
            lost = capture_ns is None
            if lost and (not repeated or tick == 0):
                warn_at_most_every_10_s(bus.log, "repeat", "nothing arrived for tick %d; repeating the commit", tick)
                bus.put(bus.keys.commit, "commit", **{**last_commit, "next_capture_ns": 0})
                repeated = True
                continue
            if lost:
                warn_at_most_every_10_s(bus.log, "lost", "nothing arrived for tick %d again; every camera holds", tick)
                targets, fallbacks, capture_ns = current, list(range(N)), slot_ns  # when it was due
                if period_s:  # the next slot a period from now, not a burst of the slots missed
                    slot0 = now_ns() + int(period_s * 1e9) - int((tick + 1) * period_s * 1e9)
            consensus_s = time.perf_counter() - start
            commit_ns = now_ns()
            missed = repeated or (commit_ns - capture_ns) / 1e9 > budget_s
            repeated = False
            self._count(missed, fallbacks, consensus_s, (commit_ns - capture_ns) / 1e9)
            last = timing.ticks > 0 and tick >= timing.ticks - 1
            next_ns = slot0 + int((tick + 1) * period_s * 1e9) if period_s else 0
            last_commit = dict(tick=tick, capture_ns=capture_ns, targets=[int(v) for v in targets],
                               fallbacks=fallbacks, next_capture_ns=next_ns, commit_ns=commit_ns,
                               consensus_s=consensus_s, plan_s=plan_s, encode_s=encode_s, deadline_missed=bool(missed),
                               last=last)
            bus.put(bus.keys.commit, "commit", **last_commit)
            current = np.asarray(targets)
            tick += 1
            if last:
                bus.log.info("committed %d ticks; done", tick)
                stop.wait()

    def _count(self, missed, fallbacks, consensus_s, capture_to_commit_s):
        telemetry = self.bus.telemetry
        if missed:
            telemetry.deadline_miss.inc()
        for i in fallbacks:
            telemetry.fallback.labels(agent=str(i)).inc()
        telemetry.observe_stage("consensus", consensus_s)
        telemetry.ticks.inc()
        telemetry.end_to_end.labels(path="capture_to_commit").observe(capture_to_commit_s)


def resume_point(bus, cameras):
    """(the tick to plan, the cameras' viewpoints) of a run the world is in, or None at a run's start."""
    reply = bus.ask(bus.keys.world_state, schema.encode("state_request"), timeout_s=1.0)
    if reply is None or reply.ok is None:
        return None
    state = bus.decode(bus.keys.world_state, "world_state", reply.ok.payload.to_bytes())
    if state is None or state["tick"] < 0 or len(state["targets"]) != cameras:
        return None
    return state["tick"], state["targets"]
