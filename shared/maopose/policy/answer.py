"""Consensus across processes, the agents' half: one agent's state between its feature (read on
the bus's reader thread) and the coordinator's plan query (on zenoh's query thread). A query that
comes before its tick's feature is answered when the feature is in. A query may ask `through` a
later agent: the agents this process serves after the asked one answer it in turn, each on its own
key, so that one query plans all of a process's agents. Where the next agent lives in another
process, it is told the plans so far and plans ahead (the coordinator's half:
policy/consensus_bus.py). An agent process (AgentProcess) serves one or several agents, their
features encoded together."""

import threading
import time

import numpy as np

from ..plumbing.schema import joints_from_wire
from .camera_agent import Encoder
from .consensus_bus import warn_at_most_every_10_s
from .fused_view import viewpoint_sight


class FusedSight:
    """The viewpoints' share of the last fused people (fused_view.viewpoint_sight), computed once a
    tick for the agents of a process from the people the plan query carries (fused state)."""

    def __init__(self, dome, log):
        self.dome, self.log = dome, log
        self.lock = threading.Lock()
        self.tick, self.sight = None, np.zeros(dome.size, np.float32)

    def of(self, tick, people):
        """The sight for `tick` from the query's `people` (pose3d's (m, J, 4)); a query that came
        without them (fusion late) plans on the last tick's, said in the log."""
        with self.lock:
            if self.tick != tick and people is not None:
                self.tick, self.sight = tick, viewpoint_sight(self.dome, joints_from_wire(people)[..., :3])
            elif self.tick != tick:
                warn_at_most_every_10_s(self.log, "fused", "tick %d: the plan query carries no fused people; "
                                        "C3 from tick %s", tick, self.tick)
            return self.sight

    def known(self, tick):
        """The sight of `tick` if it is in (to plan ahead with), else None."""
        with self.lock:
            return self.sight if self.tick == tick else None


class AgentService:
    """One agent's state between its feature (read on the bus's reader thread) and its plan query
    (on zenoh's query thread)."""

    def __init__(self, bus, agent, feature_shape, dome, sights=None):
        """sights: the process's FusedSight, for agents of the fused state."""
        self.bus, self.agent, self.feature_shape, self.dome = bus, agent, feature_shape, dome
        self.sights = sights
        self.id = agent.index
        self.state = threading.Condition()
        self.encoded = {"tick": None, "capture_ns": 0, "encode_s": 0.0}
        self.pending = None  # a plan query that came before its tick's feature: request, respond, arrival
        self.next = None     # the next agent in Consensus order, when this process serves it too
        self.tell_next = None   # tell_next(tick, plans): when another process serves it
        self.speculated = None  # (tick, earlier plans, plan): this tick's plan, made ahead
        self.answered = None    # the last tick answered (a hint that comes later is stale)

    def plan(self, tick, earlier, sight=None):
        """This tick's plan after the `earlier` ones, and the seconds it took (0 if made ahead);
        `sight` for C3 (fused state)."""
        if self.speculated is not None and self.speculated[:2] == (tick, tuple(earlier)):
            return self.speculated[2], 0.0
        start = time.perf_counter()
        plan = self.agent.plan(self.agent.heard(earlier), sight)
        compute_s = time.perf_counter() - start
        self.bus.telemetry.observe_stage("agent_plan", compute_s)
        return plan, compute_s

    def speculate(self, tick, earlier):
        """Plan ahead for the query the coordinator will send next, while our reply is on its way."""
        sight = self.sights.known(tick) if self.agent.fused else None
        if self.agent.fused and sight is None:  # C3 comes with the query: nothing to plan ahead with
            return
        with self.state:
            if (self.encoded["tick"] == tick and self.answered != tick
                    and (self.speculated is None or self.speculated[0] != tick)):
                self.speculated = (tick, tuple(earlier), self.plan(tick, earlier, sight)[0])

    def earlier_problem(self, earlier):
        """What is wrong with the plans said to come before this agent's, or None."""
        if len(earlier) != self.id or not all(0 <= v < self.dome.size for v in earlier):
            return f"agent {self.id} expected {self.id} earlier plans on the dome, got {earlier}"
        return None

    def on_planned(self, key, m):
        """The previous agent's answer, told from another process."""
        problem = self.earlier_problem(m["earlier"])
        if problem:
            self.bus.telemetry.bad_message(key, problem)
            return
        self.speculate(m["tick"], m["earlier"])

    def answer(self, request, respond, arrived):
        """Reply with this tick's plan; if the query asks `through` a later agent and this process
        serves the next one, it answers the same query in turn (one query for a process's agents)."""
        start = time.perf_counter()
        tick = request["tick"]
        sight = self.sights.of(tick, request.get("people")) if self.agent.fused else None
        plan, compute_s = self.plan(tick, request["earlier"], sight)
        self.answered = tick
        plans = list(request["earlier"]) + [plan.viewpoint]
        chained = self.next if self.next is not None and (request.get("through") or 0) > self.id else None
        respond(dict(tick=tick, capture_ns=self.encoded["capture_ns"], agent=self.id,
                     viewpoint=plan.viewpoint, azimuth=plan.azimuth, elevation=plan.elevation, logp=plan.logp,
                     compute_s=compute_s, encode_s=self.encoded["encode_s"], waited_s=start - arrived),
                key=self.bus.keys.plan(self.id), last=chained is None)
        if chained is not None:
            chained.answer_in_turn(dict(request, earlier=plans), respond)
        elif self.next is not None:
            self.next.speculate(tick, plans)
        elif self.tell_next is not None:
            self.tell_next(tick, plans)

    def answer_in_turn(self, request, respond):
        """The previous agent's query, answered for this agent after it (now, or when this tick's
        feature comes); a query for a tick this agent is past ends without this agent's reply."""
        with self.state:
            self.take(request, respond, time.perf_counter(), past=lambda why: respond(None))

    def fits(self, key, m):
        """Whether a feature message fits the policy (else it is counted and dropped)."""
        if m["feature"].shape != self.feature_shape or not 0 <= m["viewpoint"] < self.dome.size:
            self.bus.telemetry.bad_message(key, f"feature {list(m['feature'].shape)} at viewpoint {m['viewpoint']}, "
                                                f"the policy wants {list(self.feature_shape)} on a "
                                                f"{self.dome.size}-viewpoint dome")
            return False
        return True

    def on_feature(self, m, z, encoded_s):
        """This tick's feature in, already encoded as `z` (in `encoded_s`, with the other agents' of
        this process); the seconds this agent's state took, encoding included."""
        start = time.perf_counter()
        with self.state:
            self.agent.ingest(m["tick"], m["feature"], m["n_people"], m["viewpoint"], first=m["tick"] == 0, z=z)
            stage_s = encoded_s + time.perf_counter() - start
            self.encoded.update(tick=m["tick"], capture_ns=m["capture_ns"], encode_s=stage_s)
            waiting, self.pending = self.pending, None
            if waiting and waiting[0]["tick"] == m["tick"]:
                self.answer(*waiting)
            elif waiting and waiting[0]["tick"] > m["tick"]:
                self.pending = waiting
            elif waiting:
                waiting[1](f"agent {self.id}: the feature of tick {waiting[0]['tick']} never came")
        self.bus.telemetry.observe_stage("agent_encode", stage_s)
        return stage_s

    def on_plan(self, request, respond):
        problem = self.earlier_problem(request["earlier"])
        if problem:
            respond(problem)
            return
        with self.state:
            self.take(request, respond, time.perf_counter(), past=respond)

    def take(self, request, respond, arrived, past):
        """Answer now if this tick's feature is in, later if it is to come (a newer query replaces
        an older one), or say past(why) if this agent is past the tick. Under self.state."""
        tick = request["tick"]
        if self.encoded["tick"] == tick:
            self.answer(request, respond, arrived)
        elif self.encoded["tick"] is not None and self.encoded["tick"] > tick:
            past(f"agent {self.id} is past tick {tick} (at {self.encoded['tick']})")
        else:
            if self.pending:
                self.pending[1](f"agent {self.id}: superseded by the query of tick {tick}")
            self.pending = (request, respond, arrived)


class AgentProcess:
    """The agents one process serves, wired for Consensus: each its AgentService, each told when the
    agent before it answered (directly in this process, by a `planned` message across processes),
    and a tick's features encoded together for all of them, who then say they are ready at once."""

    def __init__(self, bus, agents, feature_shape, dome, cameras):
        self.bus, self.agents = bus, agents
        sights = FusedSight(dome, bus.log)
        self.services = {bus.keys.feature(i): AgentService(bus, agent, feature_shape, dome, sights)
                         for i, agent in agents.items()}
        by_id = {service.id: service for service in self.services.values()}
        for service in self.services.values():
            service.next = by_id.get(service.id + 1)
            if service.next is None and service.id + 1 < cameras:
                service.tell_next = lambda tick, plans, i=service.id: bus.put(bus.keys.planned(i), "planned",
                                                                              tick=tick, earlier=plans)
            if service.id > 0 and service.id - 1 not in by_id:
                bus.subscribe(bus.keys.planned(service.id - 1), "planned", service.on_planned)
        ids = tuple(agents)
        self.encoders = {ids: Encoder([agents[i].weights for i in ids])}  # by the agents a tick's features are for
        warm_up(self.encoders[ids], list(agents.values()), feature_shape)

    def on_features(self, items):
        """A tick's features [(key, fields)], encoded together, then each agent's own work."""
        fit = [(self.services[key], m) for key, m in items if self.services[key].fits(key, m)]
        if not fit:
            return
        these = tuple(service.id for service, _ in fit)
        if these not in self.encoders:
            self.encoders[these] = Encoder([self.agents[i].weights for i in these])
        start = time.perf_counter()
        z = self.encoders[these](np.stack([m["feature"] for _, m in fit]))
        encoded_s = time.perf_counter() - start
        stage_s = max(service.on_feature(m, z_i, encoded_s) for (service, m), z_i in zip(fit, z))
        # one `ready` for the agents of this tick's features, on the first one's key
        first, m = fit[0]
        self.bus.put(self.bus.keys.ready(first.id), "ready", tick=m["tick"], capture_ns=m["capture_ns"], agent=first.id,
                     viewpoint=m["viewpoint"], stage_s=stage_s, agents=list(these))

    def serve(self, bus):
        """Answer each agent's plan queries and say it is there."""
        for service in self.services.values():
            bus.queryable(bus.keys.plan(service.id), service.on_plan)
            bus.announce(ident=service.id)


def warm_up(encoder, agents, feature_shape):
    """First passes are slow (allocation, kernel choice): pay for them before joining."""
    zeros = np.zeros(feature_shape, np.float16)
    for _ in range(3):
        for agent, z in zip(agents, encoder(np.stack([zeros] * len(agents)))):
            agent.ingest(-1, zeros, 0, 0, first=True, z=z)
            agent.plan(agent.heard([]), np.zeros(agent.dome.size))
