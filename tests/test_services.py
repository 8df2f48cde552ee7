"""The distributed stack on loopback zenoh: real processes, a real bus, real Prometheus endpoints.

Parity with the in-process evaluation (on one host and on two behind a delayed link), an agent
killed and restarted, a backbone killed, and every kind of bad message sent to running services.
"""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from maopose.plumbing import schema
from maopose.plumbing.bus import zenoh_config
from maopose.plumbing.keys import Keys
from maopose.plumbing.link import DelayLine
from maopose.stack import StackOptions, check_parity, run

pytestmark = pytest.mark.slow  # real services, a real bus: make test-fast leaves these out

SHIPPED = "maopose=models/maopose-5cam.pt"
GENEROUS_MS = 5000.0  # parity: no agent may fall back for being slow on a loaded CI machine


def parity_options(policy, frames):
    return StackOptions(policy=policy, frames=frames, rate=0, ready_deadline_ms=GENEROUS_MS,
                        plan_deadline_ms=GENEROUS_MS, fusion_deadline_ms=GENEROUS_MS)


@pytest.mark.parametrize("policy, frames", [("random", 15), ("greedy", 8), (SHIPPED, 12)])
def test_distributed_run_has_the_paths_and_mpjpe_of_maopose_eval(policy, frames):
    options = parity_options(policy, frames)
    status = []
    summary, stack = run(options, status=status.append)
    ready = 2 + 5 * (2 if policy == SHIPPED else 1)  # world, fusion, a backbone (and an agent) per camera
    assert status[0].startswith("waiting for the first tick: ") and f" of {ready} ready" in status[0], status[0]
    assert summary["ticks"] == frames and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
    assert summary["mpjpe_ticks"] == frames and summary["late_messages"] == 0
    assert not stack.killed, f"{stack.killed} did not end on SIGTERM"
    parity = check_parity(options, summary)
    assert parity["paths_equal"], (summary["paths"], parity)
    assert parity["max_abs_mpjpe_diff_mm"] <= 1e-6


def test_parity_holds_with_every_camera_in_one_backbone_and_one_agent_process_as_zenoh_clients():
    options = parity_options(SHIPPED, 12)
    options.cameras_per_backbone, options.agents_per_process, options.zenoh_mode = 5, 5, "client"
    options.detector = "error_hold_px=40"  # the backbones and maopose eval draw the same held mistakes
    summary, stack = run(options)
    assert {"backbone-0-4", "agent-0-4"} <= set(stack.procs)
    assert not any(n in stack.procs for n in ("backbone-1", "agent-1"))
    assert not stack.killed, f"{stack.killed} did not end on SIGTERM"
    assert summary["ticks"] == 12 and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
    parity = check_parity(options, summary)
    assert parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity


def test_parity_holds_for_agents_that_read_the_fused_people_in_their_plan_queries(tmp_path):
    """The fused state's C3 comes from fusion's pose3d, carried by the coordinator in each plan
    query; with its weights made large (so that the paths depend on it), the stack still plans
    every tick as `maopose eval` does, one agent process per camera and every agent in one."""
    import torch

    from maopose.policy import checkpoint

    agents, doc = checkpoint.load("models/maopose-fused-5cam.pt")
    w = agents.state_dict()["nets.0.head.0.weight"]
    hw = doc["meta"]["grid_hw"][0] * doc["meta"]["grid_hw"][1]
    with torch.no_grad():
        w[:, -hw:] += 2.0 * torch.randn(w.shape[0], hw, generator=torch.Generator().manual_seed(0))
    checkpoint.save(tmp_path / "loud.pt", agents, doc["meta"])
    for per_process in (1, 5):
        options = parity_options(f"maopose={tmp_path / 'loud.pt'}", 12)
        options.agents_per_process = options.cameras_per_backbone = per_process
        summary, stack = run(options)
        assert summary["ticks"] == 12 and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
        parity = check_parity(options, summary)
        assert parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity
        moved = np.abs(np.diff(np.array(summary["paths"]), axis=0)).sum()
        assert moved > 0, summary["paths"]


def test_a_delay_line_relays_every_byte_in_order_after_its_delay_each_way():
    echo = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = echo.accept()
        while data := conn.recv(4096):
            conn.sendall(data)
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    line = DelayLine(echo.getsockname(), delay_ms=20)
    try:
        with socket.create_connection(("127.0.0.1", line.port)) as client:
            sent = bytes(range(256)) * 400
            started = time.monotonic()
            client.sendall(sent)
            got = b""
            while len(got) < len(sent):
                got += client.recv(65536)
            assert time.monotonic() - started >= 0.040  # there and back
        assert got == sent
        assert min(line.held()) >= 0.020
    finally:
        line.close()
        echo.close()


def test_parity_holds_with_backbones_and_agents_on_a_second_host_behind_a_delayed_link():
    options = parity_options(SHIPPED, 12)
    options.zenoh_mode, options.link_delay_ms = "client", 2.0
    options.plan_deadline_ms = 50.0  # a loaded test machine must not turn a plan into a fallback
    summary, stack = run(options)
    for name, argv in stack.commands.items():
        router = stack.remote_endpoint if name.startswith(("backbone", "agent")) else stack.endpoint
        assert argv[argv.index("--connect") + 1] == router, name
    assert stack.remote_endpoint != stack.endpoint
    link = summary["link"]
    assert link["delay_ms"] == 2.0 and link["chunks"] > 100 and link["held_ms"]["p50"] >= 2.0, link
    assert summary["ticks"] == 12 and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
    parity = check_parity(options, summary)
    assert parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity


def test_parity_holds_with_the_backbones_on_board_the_agent_processes():
    options = parity_options(SHIPPED, 12)
    options.agents_per_process, options.onboard_backbone = 2, True
    summary, stack = run(options)
    assert set(stack.procs) == {"fusion", "agent-0-1", "agent-2-3", "agent-4", "world", "coordinator"}
    assert "--backbones-on-board" in stack.commands["coordinator"]  # its ticks dated by the agents' ready
    assert not stack.killed, f"{stack.killed} did not end on SIGTERM"
    assert summary["ticks"] == 12 and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
    parity = check_parity(options, summary)
    assert parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity


def test_real_panoptic_frames_run_on_the_stack_past_their_end_with_parity_over_them(poses_dir):
    """The 20 shipped Panoptic frames are 7 at 10 fps: the stack plays them back and forth for as
    many ticks as asked, and matches `maopose eval`, which plays them once, over those 7."""
    options = parity_options(SHIPPED, 10)
    options.scene, options.agents_per_process, options.onboard_backbone = f"panoptic:{poses_dir}", 5, True
    summary, stack = run(options)
    assert summary["ticks"] == 10 and summary["fallbacks"] == 0 and summary["bad_messages"] == 0
    assert not stack.killed, f"{stack.killed} did not end on SIGTERM"
    parity = check_parity(options, summary)
    assert parity["frames"] == 7 and parity["paths_equal"] and parity["max_abs_mpjpe_diff_mm"] <= 1e-6, parity


def collect(replies):
    """A plan query's respond(), keeping the replies."""
    return lambda result, key=None, last=True: replies.append(result)


def two_agents_with_tick_3_encoded(hd_dome):
    """Agents 0 and 1 of the shipped policy as the agent service runs them (no bus), each with its
    feature of tick 3 in."""
    from types import SimpleNamespace

    from maopose.policy.camera_agent import CameraAgent
    from maopose.policy.planner import load_planner
    from maopose.plumbing.telemetry import Telemetry
    from maopose.policy.answer import AgentService

    planner = load_planner("models/maopose-5cam.pt")
    shape = tuple(planner.meta["feature_shape"])
    bus = SimpleNamespace(telemetry=Telemetry("agent"), keys=Keys(), put=lambda *args, **fields: None)
    first, second = (AgentService(bus, CameraAgent(planner.weights(i), i, hd_dome, planner.kappa), shape, hd_dome)
                     for i in (0, 1))
    feature = np.random.default_rng(0).random(shape).astype(np.float16)
    for service, viewpoint in ((first, 4), (second, 11)):
        z = service.agent.encode(feature[None])[0]
        service.on_feature(dict(tick=3, capture_ns=1, feature=feature, n_people=7, viewpoint=viewpoint), z, 0.0)
    return first, second


def test_an_agent_process_plans_its_next_agent_ahead_and_uses_it_only_for_the_same_earlier_plans(hd_dome):
    first, second = two_agents_with_tick_3_encoded(hd_dome)
    first.next = second
    replies = []
    first.on_plan(dict(tick=3, earlier=[], deadline_ns=0), collect(replies))
    mine = replies[0]["viewpoint"]
    assert second.speculated[:2] == (3, (mine,))
    for earlier in ([mine], [(mine + 1) % hd_dome.size]):
        second.on_plan(dict(tick=3, earlier=earlier, deadline_ns=0), collect(replies))
        assert replies[-1]["viewpoint"] == second.agent.plan(second.agent.heard(earlier)).viewpoint
    assert replies[1]["compute_s"] == 0.0 < replies[2]["compute_s"]  # made ahead, then made on asking


def test_one_query_through_a_later_agent_is_answered_by_each_agent_of_the_process_in_turn(hd_dome):
    first, second = two_agents_with_tick_3_encoded(hd_dome)
    first.next = second
    said = []
    respond = lambda result, key=None, last=True: said.append((result, key, last))  # noqa: E731
    first.on_plan(dict(tick=3, earlier=[], deadline_ns=0, through=1), respond)
    (mine, key0, more0), (theirs, key1, last1) = said
    assert (key0, more0, key1, last1) == ("maopose/agent/0/plan", False, "maopose/agent/1/plan", True)
    assert theirs["agent"] == 1 and theirs["viewpoint"] == second.agent.plan(
        second.agent.heard([mine["viewpoint"]])).viewpoint
    # the next agent's feature not in yet: it answers when its feature comes
    second.encoded["tick"] = 2
    said.clear()
    first.on_plan(dict(tick=3, earlier=[], deadline_ns=0, through=1), respond)
    assert [last for _, _, last in said] == [False] and second.pending is not None
    feature = np.zeros(second.feature_shape, np.float16)
    second.on_feature(dict(tick=3, capture_ns=1, feature=feature, n_people=0, viewpoint=11),
                      second.agent.encode(feature[None])[0], 0.0)
    assert [(r["agent"], last) for r, _, last in said] == [(0, False), (1, True)]
    # the next agent past the tick: the query ends without its reply
    second.encoded["tick"] = 4
    said.clear()
    first.on_plan(dict(tick=3, earlier=[], deadline_ns=0, through=1), respond)
    assert [(r and r["agent"], last) for r, _, last in said] == [(0, False), (None, True)]


def test_an_agent_told_the_previous_answer_by_another_process_plans_ahead(hd_dome):
    first, second = two_agents_with_tick_3_encoded(hd_dome)
    told = []
    first.tell_next = lambda tick, plans: told.append((tick, plans))
    replies = []
    first.on_plan(dict(tick=3, earlier=[], deadline_ns=0), collect(replies))
    assert told == [(3, [replies[0]["viewpoint"]])]
    second.on_planned("maopose/agent/0/planned", dict(tick=3, earlier=[0, 1]))  # not one plan: dropped, counted
    assert second.speculated is None
    assert second.bus.telemetry.bad_messages.labels(key="maopose/agent/0/planned")._value.get() == 1
    second.on_planned("maopose/agent/0/planned", dict(tick=3, earlier=told[0][1]))
    second.on_plan(dict(tick=3, earlier=told[0][1], deadline_ns=0), collect(replies))
    assert replies[1]["compute_s"] == 0.0
    assert replies[1]["viewpoint"] == second.agent.plan(second.agent.heard(told[0][1])).viewpoint
    second.speculated = None
    second.on_planned("maopose/agent/0/planned", dict(tick=3, earlier=told[0][1]))  # after the answer: stale
    assert second.speculated is None


def test_fusion_waits_for_a_ticks_views_until_its_deadline_even_when_the_next_tick_has_begun():
    from maopose.fusion.ticks import due_ticks
    views = {3: {0: "v", 1: "v"}, 4: {0: "v"}, 5: {0: "v", 1: "v", 2: "v"}}  # tick 3 lacks camera 2
    capture_ns = {3: 300, 4: 400, 5: 500}
    everyone = {0, 1, 2}
    assert due_ticks(views, capture_ns, 2, everyone, captured_before_ns=0) == []
    assert due_ticks(views, capture_ns, 2, {0, 1}, captured_before_ns=0) == [3]      # camera 2's backbone left
    assert due_ticks(views, capture_ns, 2, everyone, captured_before_ns=301) == [3]  # tick 3's deadline passed
    assert due_ticks(views, capture_ns, 2, everyone, captured_before_ns=401) == [3, 4, 5]  # 5 is whole
    assert due_ticks(views, capture_ns, 3, everyone, captured_before_ns=401) == [4, 5]


def test_fusion_sleeps_until_the_oldest_unfused_ticks_deadline_and_no_longer_than_its_idle_wait():
    from maopose.fusion.ticks import IDLE_WAIT_S, wait_s
    ms = 1_000_000
    assert wait_s({}, 2, 80 * ms, now=0) == IDLE_WAIT_S                            # nothing to wait for
    assert wait_s({3: 100 * ms, 4: 200 * ms}, 2, 80 * ms, now=150 * ms) == pytest.approx(0.030)
    assert wait_s({3: 100 * ms, 4: 200 * ms}, 3, 80 * ms, now=150 * ms) == pytest.approx(0.1)  # 4's, capped
    assert wait_s({3: 100 * ms}, 2, 80 * ms, now=300 * ms) == 0.0                   # overdue: fuse at once
    assert wait_s({3: 100 * ms}, 3, 80 * ms, now=0) == IDLE_WAIT_S                  # already fused


def metric(text, name, **labels):
    from prometheus_client.parser import text_string_to_metric_families
    total = 0.0
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                total += s.value
    return total


def bus_client(stack):
    return zenoh.open(zenoh_config("client", connect=stack.endpoint))


def send_bad_messages(stack):
    """Every kind of bad input to running services: garbage, wrong version, wrong shape, NaN."""
    keys = Keys()
    session = bus_client(stack)
    good = msgpack.unpackb(schema.encode("feature", tick=10 ** 6, capture_ns=0, camera=0, viewpoint=0, n_people=0,
                                         feature=np.zeros((21, 14, 24), np.float16), stage_s=0.0))
    nan = np.zeros((21, 14, 24), np.float16)
    nan[1, 2, 3] = np.nan
    wrong_shape = schema._pack_value(np.zeros((21, 7, 24), np.float16))  # valid message, not the policy's shape
    bad = [b"\x00\xffnot msgpack", msgpack.packb({**good, "v": 42}), msgpack.packb({**good, "feature": wrong_shape}),
           msgpack.packb({**good, "feature": schema._pack_value(nan)})]
    block = zenoh.CongestionControl.BLOCK  # a burst of puts must not be dropped on the way: each is counted
    for payload in bad:
        session.put(keys.feature(0), payload, congestion_control=block)    # agent 0
        session.put(keys.frame(1), payload, congestion_control=block)      # backbone 1
        session.put(keys.pose2d(2), payload, congestion_control=block)     # fusion and coordinator
        session.put(keys.commit, payload, congestion_control=block)        # world
    replies = list(session.get(keys.plan(3), payload=b"garbage", timeout=2.0))  # agent 3's queryable
    session.close()
    return len(bad), replies


def run_scripted(options, script):
    """Run the stack with script(stack, monitor) on a thread of its own; the run ends when it returns.
    Returns (summary, monitor)."""
    stop, seen = threading.Event(), {}

    def on_start(stack, monitor):
        def body():
            try:
                script(stack, monitor)
            except Exception as exc:  # raised again in the test, which would otherwise fail on what it missed
                seen["error"] = exc
            finally:
                stop.set()
        seen["monitor"] = monitor
        threading.Thread(target=body, daemon=True).start()

    summary, _ = run(options, stop=stop, on_start=on_start)
    if "error" in seen:
        raise seen["error"]
    return summary, seen["monitor"]


def kill_for_2_s_and_restart(stack, monitor, process, agent, events):
    """SIGKILL `process`, start it again 2 s later, return once agent `agent`'s token is back;
    `events` gets when it was killed, restarted and had rejoined."""
    stack.kill(process, signal.SIGKILL)
    events["killed"] = time.monotonic()
    time.sleep(2.0)
    events["restarted"] = time.monotonic()
    stack.start(process)
    while len(monitor.joined.get(("agent", agent), [])) < 2:
        time.sleep(0.02)
    events["rejoined"] = monitor.joined[("agent", agent)][-1]


def test_a_reader_of_several_keys_that_falls_behind_drops_and_counts_rather_than_holds_up_the_bus():
    """Its samples are queued on zenoh's own thread, which must never wait: past the queue's room they
    are dropped and counted, and the session goes on receiving (here, a plain subscriber's samples)."""
    from types import SimpleNamespace
    from maopose.plumbing.bus import Bus
    from maopose.stack import free_port
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    flags = dict(zenoh_config=None, prefix="test", metrics_port=-1, log_level="ERROR")
    reader = Bus("reader", 0, SimpleNamespace(mode="peer", connect="", listen=endpoint, **flags))
    writer = Bus("writer", 0, SimpleNamespace(mode="peer", connect=endpoint, listen="", **flags), block=True)
    release, handled, plain = threading.Event(), [], []
    try:
        reader.subscribe_raw(["test/a", "test/b"], lambda k, p, t: (release.wait(10), handled.append(k)), capacity=2)
        reader.subscribe("test/tick", "world_state", lambda k, m: plain.append(m["tick"]))
        time.sleep(1.0)   # the peers find each other
        for i in range(30):
            writer.put_raw("test/a" if i % 2 else "test/b", b"x")
        for tick in range(5):
            writer.put("test/tick", "world_state", tick=tick, targets=[])
        deadline = time.monotonic() + 5
        while len(plain) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert plain == [0, 1, 2, 3, 4]          # the session kept receiving while the reader was stuck
        dropped = sum(reader.telemetry.registry.get_sample_value("maopose_bad_messages_total", {"key": k}) or 0
                      for k in ("test/a", "test/b"))
        release.set()
        while len(handled) + dropped < 30 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert dropped >= 30 - 2 * 2 - 1 and len(handled) + dropped == 30   # the queue's room, one in the handler
    finally:
        writer.close()
        reader.close()


def test_agent_killed_keeps_ticking_and_rejoins_within_a_second_and_bad_messages_are_dropped():
    events = {}

    def script(stack, monitor):
        while monitor.ticks() < 15:
            time.sleep(0.02)
        events["bad"] = send_bad_messages(stack)
        kill_for_2_s_and_restart(stack, monitor, "agent-2", "2", events)
        time.sleep(2.0)
        events["metrics"] = {n: stack.scrape(n) for n in ("agent-0", "backbone-1", "fusion", "world",
                                                          "agent-3", "coordinator")}
        events["alive"] = {n: p.poll() is None for n, p in stack.procs.items()}

    summary, monitor = run_scripted(StackOptions(policy=SHIPPED, seconds=60, rate=10), script)
    commits = [c for _, c in sorted(monitor.commits.items()) if c["tick"] >= 0]

    # while agent 2 was dead, ticks kept coming at 10 Hz and agent 2 held its position
    dead = [c for c in commits if events["killed"] + 0.5 < c["received_at"] < events["restarted"]]
    assert len(dead) >= 12, len(dead)
    assert all(2 in c["fallbacks"] for c in dead)
    assert all(c["targets"][2] == dead[0]["targets"][2] for c in dead)
    rate = (len(dead) - 1) / (dead[-1]["received_at"] - dead[0]["received_at"])
    assert 8.0 < rate < 12.0, rate
    # once its token is back it plans again within a second
    planning = [c for c in commits if c["received_at"] > events["rejoined"] and 2 not in c["fallbacks"]]
    assert planning and planning[0]["received_at"] - events["rejoined"] < 1.0

    # every bad message was dropped and counted where it landed; nobody died
    n_bad, replies = events["bad"]
    m = events["metrics"]
    assert metric(m["agent-0"], "maopose_bad_messages_total", key="maopose/feature/0") == n_bad
    assert metric(m["backbone-1"], "maopose_bad_messages_total", key="maopose/frame/1") == n_bad
    assert metric(m["fusion"], "maopose_bad_messages_total", key="maopose/pose2d/2") == n_bad
    assert metric(m["world"], "maopose_bad_messages_total", key="maopose/commit") == n_bad
    assert metric(m["agent-3"], "maopose_bad_messages_total", key="maopose/agent/3/plan") == 1
    assert [r.err is not None for r in replies] == [True]
    assert metric(m["coordinator"], "maopose_agent_fallback_total", agent="2") >= len(dead)
    assert all(events["alive"].values()), events["alive"]
    # the restarted agent loads torch on the same two cores: some ticks may miss the budget, not many
    # (how many miss in a steady run is a benchmark's figure, `maopose bench pipeline`)
    assert summary["deadline_misses"] <= 0.1 * summary["ticks"], summary["deadline_misses"]


def run_killing(options, name):
    """Run the stack, SIGKILL service `name` after tick 10, end at tick 40. Returns (summary,
    monitor, the last tick committed before the kill)."""
    killed = {}

    def script(stack, monitor):
        while monitor.ticks() < 10:
            time.sleep(0.02)
        stack.kill(name, signal.SIGKILL)
        killed["tick"] = max(monitor.commits)
        while monitor.ticks() < 40:
            time.sleep(0.02)

    summary, monitor = run_scripted(options, script)
    return summary, monitor, killed["tick"]


def test_views_that_come_after_fusion_went_without_them_are_counted_and_said():
    """With no fusion deadline, fusion fuses a tick on its first view (each view wakes it): the other
    cameras' views of that tick come late, and the summary and its closing line say how many."""
    from maopose.cli import summary_line

    summary, _ = run(StackOptions(policy="random", frames=10, rate=10, fusion_deadline_ms=0))
    assert summary["ticks"] == summary["mpjpe_ticks"] == 10 and summary["bad_messages"] == 0
    assert 0 < summary["late_messages"] <= 4 * 10  # each tick fused with one view at least
    assert summary_line(summary).endswith(f"; late views {summary['late_messages']:.0f}")
    assert " over " not in summary_line(summary)
    assert " mm over 9 of 10 ticks; " in summary_line(dict(summary, mpjpe_ticks=9, late_messages=0.0))


def test_killed_backbone_costs_its_views_not_the_tick():
    summary, monitor, killed_at = run_killing(StackOptions(policy="random", seconds=60, rate=20), "backbone-1")
    after = [t for t in monitor.evals if t > killed_at + 5]
    assert len(after) >= 20                  # fusion kept producing 3D poses and MPJPE
    assert summary["ticks"] >= 40            # and the clock kept ticking
    assert all(np.isfinite(monitor.evals[t]) for t in after)


def test_a_camera_killed_with_its_backbone_on_board_costs_its_views_and_plans_not_the_tick():
    options = StackOptions(policy=SHIPPED, seconds=60, rate=10, onboard_backbone=True)
    _, monitor, killed_at = run_killing(options, "agent-2")
    later = [c for t, c in sorted(monitor.commits.items()) if t > killed_at + 5]
    assert len(later) >= 20 and all(2 in c["fallbacks"] for c in later)   # camera 2 holds its position
    assert all(c["targets"][2] == later[0]["targets"][2] for c in later)
    # the other four still plan (a loaded machine may make one late now and then)
    assert sum(bool(set(c["fallbacks"]) - {2}) for c in later) <= 0.1 * len(later)
    after = [t for t in monitor.evals if t > killed_at + 5]
    assert len(after) >= 20 and all(np.isfinite(monitor.evals[t]) for t in after)  # fusion goes on without it


def test_every_camera_cut_off_keeps_the_clock_going_and_planning_comes_back():
    """Every agent and backbone in one process, killed: no answer comes for any tick, yet the clock
    goes on, every camera holding; restarted, the agents plan again."""
    events = {}

    def script(stack, monitor):
        while monitor.ticks() < 10:
            time.sleep(0.02)
        kill_for_2_s_and_restart(stack, monitor, "agent-0-4", "0", events)
        time.sleep(1.5)

    options = StackOptions(policy=SHIPPED, seconds=60, rate=10, agents_per_process=5, onboard_backbone=True)
    summary, monitor = run_scripted(options, script)
    commits = [c for _, c in sorted(monitor.commits.items()) if c["tick"] >= 0]
    cut_off = [c for c in commits if events["killed"] + 0.5 < c["received_at"] < events["restarted"]]
    assert len(cut_off) >= 10, f"the clock stopped: {len(cut_off)} ticks in 1.5 s"  # 10 Hz, no token to wait for
    assert all(c["fallbacks"] == list(range(5)) and c["deadline_missed"] for c in cut_off)
    assert all(c["targets"] == cut_off[0]["targets"] for c in cut_off)
    planning = [c for c in commits if c["received_at"] > events["rejoined"] and not c["fallbacks"]]
    assert planning and planning[0]["received_at"] - events["rejoined"] < 1.0


def test_the_default_policy_is_the_shipped_checkpoint_only_where_its_features_fit(hd_dome):
    from maopose.dome import from_spec
    from maopose.stack import default_policy
    assert default_policy(5, hd_dome).endswith("models/maopose-5cam.pt")
    assert default_policy(5, from_spec("vga")) == "random"  # 640x480 images: feature maps of another height
    assert default_policy(3, hd_dome) == "random"  # none shipped for 3 cameras


@pytest.mark.parametrize("args, message", [
    (["--cameras", "99"], "cameras"),
    (["--policy", "maopose=models/missing.pt"], "checkpoint not found"),
    (["--policy", "maopose=models/maopose-5cam.pt", "--cameras", "4"], "trained for 5 cameras"),
    (["--scene", "nowhere"], "--scene 'nowhere'"),
    (["--detector", "error_hold_px=x"], "--detector 'error_hold_px=x'"),
    (["--parity"], "--parity needs --frames"),
    (["--record", "/nonexistent/session.mcap"], "not a writable directory"),
    (["--agents-per-process", "0"], "--agents-per-process 0"),
    (["--seconds", "-5"], "--seconds -5.0: expected a duration above 0"),
    (["--rt-priority", "100"], "--rt-priority 100: expected 1-99"),
    (["--link-delay-ms", "5"], "--link-delay-ms: needs --zenoh-mode client"),
    (["--link-delay-ms", "-1", "--zenoh-mode", "client"], "--link-delay-ms -1.0: expected 0 to 1000 ms"),
])
def test_up_refuses_bad_input_before_starting_anything(args, message, capsys):
    from maopose.cli import main
    assert main(["up", "--quiet"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_low_latency_holds_the_pm_qos_request_for_the_run_and_says_when_it_cannot(tmp_path):
    from maopose.errors import InputError
    from maopose.plumbing.realtime import cpus_awake

    request = tmp_path / "cpu_dma_latency"
    request.write_bytes(b"")
    with cpus_awake(True, str(request)):
        assert request.read_bytes() == struct.pack("i", 0)  # 0 us: no idle state with an exit latency
    with pytest.raises(InputError, match="--low-latency: cannot open .*missing"):
        with cpus_awake(True, str(tmp_path / "missing")):
            pass
    with cpus_awake(False, str(tmp_path / "missing")):  # off: nothing is touched
        pass


@pytest.mark.parametrize("command, variable, expected", [
    ("world", "MAOPOSE_CAMERAS=five", "world: error: MAOPOSE_CAMERAS='five': expected an integer"),
    ("backbone", "MAOPOSE_BACKBONE_CAMERAS=0;1", "backbone: error: MAOPOSE_BACKBONE_CAMERAS='0;1': expected "
                                                 "integers separated by commas, e.g. 0,1,2"),
    ("fusion", "MAOPOSE_FUSION_DEADLINE_MS=80ms", "fusion: error: MAOPOSE_FUSION_DEADLINE_MS='80ms': expected a number"),
    ("agent --agent 7", "", "agent: error: --agent 7: expected an agent id from 0 to 4 (--cameras 5)"),
    ("recorder --out /proc/session.mcap", "", "recorder: error: /proc/session.mcap: cannot write the session there "
                                              "(No such file or directory); expected a path in a writable directory"),
])
def test_a_service_refuses_bad_input_in_one_line(command, variable, expected):
    service, *args = command.split()
    name, _, value = variable.partition("=")
    bad = subprocess.run([sys.executable, "-m", f"services.{service}", *args], capture_output=True, text=True,
                         timeout=60, env=dict(os.environ, **({name: value} if name else {})))
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [expected]


def test_a_service_runs_every_thread_under_sched_fifo_at_its_rt_priority_and_refuses_a_bad_one(tmp_path):
    from maopose.errors import InputError
    from maopose.plumbing.realtime import check_realtime

    bad = subprocess.run([sys.executable, "-m", "services.world", "--rt-priority", "120"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == \
        ["world: error: --rt-priority 120: expected 1-99 (or 0: the normal scheduler)"]
    try:
        check_realtime(10)
    except InputError as exc:
        pytest.skip(f"this machine refuses SCHED_FIFO: {exc}")
    log = tmp_path / "world.log"
    with open(log, "w") as out:
        world = subprocess.Popen([sys.executable, "-m", "services.world", "--rt-priority", "10", "--frames", "3"],
                                 stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while "waiting for commits" not in log.read_text() and time.monotonic() < deadline:
            assert world.poll() is None, log.read_text()
            time.sleep(0.1)
        threads = [int(t) for t in os.listdir(f"/proc/{world.pid}/task")]
        assert len(threads) > 3  # Python's, numpy's and zenoh's
        assert {os.sched_getscheduler(t) for t in threads} == {os.SCHED_FIFO}
        assert {os.sched_getparam(t).sched_priority for t in threads} == {10}
    finally:
        world.send_signal(signal.SIGTERM)
        assert world.wait(30) == 0


def test_bench_host_measures_how_late_a_thread_wakes(capsys):
    from maopose.cli import main
    assert main(["bench", "host", "--seconds", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    late = result["late_ms"]
    assert result["wakeups"] > 100 and 0 <= late["p50"] <= late["p99"] <= late["p999"] <= late["max"]
    assert result["stalls_over_20ms"] <= result["stalls_over_5ms"] <= result["wakeups"]
    assert result["steal_s"] >= 0
    assert result["machine"]["cpu"] and result["machine"]["cpus"] == os.cpu_count()  # what the figures came from


def test_bench_bus_times_rounds_of_five_real_queries(capsys):
    from maopose.cli import main
    assert main(["bench", "bus", "--repeats", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["agents"] == 5 and result["rounds"] == 5
    for mode in ("at_rate", "back_to_back"):
        round_ms, get_ms = result[mode]["round_ms"], result[mode]["get_ms"]
        assert 0 < get_ms["p50"] <= round_ms["p50"] and round_ms["p50"] <= round_ms["p99"]


def test_bench_consensus_times_the_torch_agents_and_the_camera_agents_the_services_run(capsys):
    from maopose.cli import main
    assert main(["bench", "consensus", "--repeats", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["agents"] == 5
    camera_agent = result["camera_agent"]
    for forward, round_ms in [(result["policy_forward_ms"], result["round_ms"]),
                              (camera_agent["forward_ms"], camera_agent["round_ms"])]:
        assert 0 < forward["p50"] <= forward["p99"] and forward["p50"] < round_ms["p50"] <= round_ms["p99"]


def test_the_table_of_exposures_is_read_back_by_a_later_world_of_the_same_scene_and_only_by_it(tmp_path,
                                                                                                 monkeypatch):
    from maopose.plumbing.node import parser, world_of
    from maopose.world import exposures_cache
    from maopose.world.publish import Exposures

    args = parser("test").parse_args(["--frames", "6"])
    world = world_of(args)
    first = Exposures(world, tmp_path)
    again = Exposures(world_of(args), tmp_path)
    assert first.read_from is None and again.read_from is not None
    assert all(np.array_equal(a, b) for a, b in zip(first.table, again.table))
    other = Exposures(world_of(parser("test").parse_args(["--frames", "6", "--seed", "3"])), tmp_path)
    assert other.read_from is None   # other people: another table
    assert len(list(tmp_path.glob("*.npz"))) == 2
    again.read_from.write_bytes(b"not a table")   # a damaged file is computed again, and replaced
    assert Exposures(world_of(args), tmp_path).read_from is None and Exposures(world, tmp_path).read_from
    monkeypatch.setattr(exposures_cache, "KEEP", 1)   # only the most recently used are kept
    Exposures(world_of(parser("test").parse_args(["--frames", "5"])), tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1
