"""Consensus across processes, the coordinator's half: who reported for which tick (Readiness), and
one round of plan queries in ID order (ask_round), each carrying the earlier agents' plans and
answered by every agent of the asked one's process in turn; the agents' half, answering, is
policy/answer.py's AgentService."""

import threading
import time
from dataclasses import dataclass

import numpy as np

from ..plumbing import schema
from ..plumbing.bus import now_ns


class Readiness:
    """Who reported for which tick (cameras their 2D poses, agents their `ready`), and when the
    tick was captured."""

    def __init__(self):
        self.cond = threading.Condition()
        self.ready, self.capture_ns = {}, {}

    def mark(self, tick, who, capture_ns):
        with self.cond:
            self.ready.setdefault(tick, set()).add(who)
            self.capture_ns.setdefault(tick, capture_ns)
            self.cond.notify_all()

    def wait(self, tick, expected, deadline_s, stop):
        """Block until all of `expected()` reported for `tick`, the deadline passes or a stop."""
        with self.cond:
            while not stop.is_set():
                have = self.ready.get(tick, set())
                left = deadline_s - time.monotonic()
                if expected() <= have or left <= 0:
                    break
                self.cond.wait(min(left, 0.05))
            return set(self.ready.get(tick, set())), self.capture_time(tick)

    def capture_time(self, tick):
        """When `tick` was captured (None if no camera reported it); forgets older ticks."""
        with self.cond:
            for old in [t for t in self.ready if t < tick - 2]:
                self.ready.pop(old), self.capture_ns.pop(old, None)
            return self.capture_ns.get(tick)


class FusedPeople:
    """Fusion's people of each tick (pose3d's), for a round whose agents read them (fused state)."""

    def __init__(self):
        self.cond = threading.Condition()
        self.people = {}

    def mark(self, tick, people):
        with self.cond:
            self.people[tick] = people
            for old in [t for t in self.people if t < tick - 2]:
                self.people.pop(old)
            self.cond.notify_all()

    def wait(self, tick, deadline_s, stop):
        """`tick`'s people, or None if they have not come by the deadline (or a stop)."""
        with self.cond:
            while tick not in self.people and not stop.is_set():
                left = deadline_s - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.05))
            return self.people.get(tick)


_last_warned = {}


def warn_at_most_every_10_s(log, what, message, *args):
    """One line per `what` every 10 s at most (a dead agent or a cut-off host must not flood the log)."""
    if time.monotonic() - _last_warned.get(what, -1e9) >= 10.0:
        log.warning(message, *args)
        _last_warned[what] = time.monotonic()


def log_fallback(log, tick, agent, why):
    warn_at_most_every_10_s(log, (agent, why), "tick %d: agent %d holds its position: %s", tick, agent, why)


MIN_QUERY_TIMEOUT_S = 0.001


@dataclass
class Round:
    """One Consensus round over the bus."""
    targets: np.ndarray     # (N,) each camera's next viewpoint (its current one where it fell back)
    capture_ns: int         # the tick's capture time, from the agents' replies (None: no agent answered)
    waited_s: float         # how long, in all, the plans waited inside the agents for their features
    plan_s: np.ndarray      # (N,) each agent's planning time (0 where it fell back)
    encode_s: np.ndarray    # (N,) each agent's encoding time
    fallbacks: list         # the agents that held their position: late, dead or garbage


def ask_round(bus, tick, current, live_agents, dome_size, features_due_ns, plan_deadline_ms, people=None):
    """Algorithm 1 over the bus: agent i is asked with the plans of agents 0..i-1, through the last
    agent: the agents its process serves after it answer the same query in turn (one query per
    process, not per agent). An agent may wait for its feature until `features_due_ns`, then has
    `plan_deadline_ms`; an agent a query did not reach is asked on its own. `people`: the tick's
    fused people (pose3d's), carried in every query for agents of the fused state."""
    with_people = {} if people is None else {"people": people}
    N = len(current)
    targets, capture_ns, waited_s = [], None, 0.0
    plan_s, encode_s, fallbacks = np.zeros(N), np.zeros(N), []

    def hold(why):  # late, dead, not ready or garbage: the next agent holds its position
        i = len(targets)
        targets.append(int(current[i]))
        fallbacks.append(i)
        log_fallback(bus.log, tick, i, why)

    while len(targets) < N:
        i = len(targets)
        if i not in live_agents:
            hold("dead (no liveliness token)")
            continue
        deadline_ns = max(features_due_ns, now_ns()) + int(plan_deadline_ms * 1e6)
        request = schema.encode("plan_request", tick=tick, earlier=targets, deadline_ns=deadline_ns, through=N - 1,
                                **with_people)
        asked_ns = now_ns()
        # a coordinator descheduled past the deadline still gives the agent a millisecond
        timeout_s = max((deadline_ns - now_ns()) / 1e9, MIN_QUERY_TIMEOUT_S)
        for reply in bus.replies(bus.keys.plan(i), request, timeout_s):
            if reply.ok is None:
                hold(f"error reply: {reply.err.payload.to_string() if reply.err else '?'} after "
                     f"{(now_ns() - asked_ns) / 1e6:.1f} ms")
                break
            key, j = str(reply.ok.key_expr), len(targets)
            answer = bus.decode(key, "plan_reply", reply.ok.payload.to_bytes())
            if (answer is None or key != bus.keys.plan(j) or answer["agent"] != j or answer["tick"] != tick
                    or not 0 <= answer["viewpoint"] < dome_size):
                if answer is not None:
                    bus.telemetry.bad_message(key, f"plan {answer} does not fit agent {j} at tick {tick}")
                hold("a bad plan reply")
                break
            waited_s += answer["waited_s"]
            targets.append(int(answer["viewpoint"]))
            capture_ns = answer["capture_ns"]
            plan_s[j], encode_s[j] = answer["compute_s"], answer["encode_s"]
            if len(targets) == N:
                break
        if len(targets) == i:
            hold("no reply by the deadline")
    return Round(np.array(targets), capture_ns, waited_s, plan_s, encode_s, fallbacks)
