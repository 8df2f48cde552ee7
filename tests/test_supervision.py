"""`maopose up` keeps its services up: each one killed from outside is restarted, the gap is shown
while it lasts and counted after; a service that dies at every start stops the run in one line;
and nothing of the stack listens outside loopback."""

import ipaddress
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from maopose.cli import summary_line
from maopose.faults import VICTIMS, cost_of, kill_each, recorded_ticks
from maopose.record.session import Session
from maopose.stack import StackOptions, run

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = "maopose=models/maopose-5cam.pt"
pytestmark = pytest.mark.slow


def listening_sockets(pids):
    """(protocol, address) of every TCP socket listening and every UDP socket bound by `pids`, read
    from /proc (no psutil, no ss)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:  # a process that ended meanwhile
            continue
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/net/{proto}") as f:
            for row in list(f)[1:]:
                fields = row.split()
                local, state, inode = fields[1], fields[3], fields[9]
                if inode not in inodes or (proto.startswith("tcp") and state != "0A"):  # 0A: LISTEN
                    continue
                hex_ip = local.split(":")[0]
                raw = bytes.fromhex(hex_ip)
                # /proc writes each 32-bit word of the address in host (little-endian) order
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                found.append((proto, str(ipaddress.ip_address(raw))))
    return found


def test_every_service_killed_is_restarted_the_gap_is_shown_and_counted_and_all_is_on_loopback(tmp_path):
    events, done, lines, sockets = {}, threading.Event(), [], []
    seen = {}

    def on_start(stack, monitor):
        seen["monitor"], seen["stack"] = monitor, stack
        # a restarted service is often back within the second after which the status line calls it
        # down: shown from 0.4 s here, so that every gap a restart leaves is seen
        monitor.outages.stale_s = 0.4
        threading.Thread(target=kill_each, args=(stack, monitor, events, done, {"fusion": 1.5}), daemon=True).start()

        def watch():
            while not done.is_set():
                lines.append(monitor.status_line())
                if monitor.ticks() > 10 and not sockets:  # every service up and ticking
                    pids = [os.getpid()] + [p.pid for p in stack.procs.values()]
                    sockets.extend(listening_sockets(pids))
                time.sleep(0.1)
        threading.Thread(target=watch, daemon=True).start()

    options = StackOptions(policy=SHIPPED, rate=10, record=str(tmp_path / "session.mcap"))
    summary, stack = run(options, stop=done, on_start=on_start)
    assert "error" not in events, events.get("error")
    monitor = seen["monitor"]

    # nothing listens outside loopback: the zenoh peers, the router, the metrics, the live view
    assert len(sockets) >= len(stack.procs), sockets
    assert all(ipaddress.ip_address(address).is_loopback for _, address in sockets), sockets

    # each one restarted once, and producing again: the next kill waited for it
    assert summary["restarts"] == {name: 1 for name in VICTIMS}
    # the coordinator resumed the run where the world was: no tick started again from 0
    after = sorted(t for t, c in monitor.commits.items() if c["received_at"] > events["coordinator"]["killed_at"])
    assert after[0] >= events["coordinator"]["last_tick"] and after == list(range(after[0], after[-1] + 1))
    assert all(events[name]["back_at"] is not None for name in VICTIMS), events
    page = stack.scrape("up")
    for name in VICTIMS:
        assert f'maopose_service_restarts_total{{service="{name}"}} 1.0' in page

    # the gap was shown while it lasted ...
    # the gap was shown while it lasted (fusion's, held down 1.5 s; the others are back within about
    # the 0.4 s after which one is called down) ...
    assert any("fusion down" in line and "MPJPE stale" in line for line in lines), lines
    # ... and counted after, each as its own producer's outage only: not fusion's as the cameras',
    # nor the world's or the coordinator's as the agents'
    outages = summary["outages"]
    assert outages["fusion"]["count"] == 1 and not any(o["open"] for o in outages.values()), outages
    bystanders = {f"{kind} {i}" for kind in ("agent", "backbone") for i in (0, 3, 4)}
    assert not bystanders & set(outages), outages
    line = summary_line(summary)
    assert "fusion down 1x" in line and "fusion restarted 1x" in line and "recorder restarted 1x" in line
    assert f"over {summary['mpjpe_ticks']} of {summary['ticks']} ticks" in line

    # a burst of bad messages on every key: each counted, no tick lost, no deadline missed
    garbage = events["garbage"]
    during = sorted(t for t, c in monitor.commits.items() if garbage["started_at"] <= c["received_at"] <= garbage["ended_at"])
    assert len(during) >= 40 and summary["bad_messages"] >= garbage["sent"] > 3000, (during, garbage)
    assert cost_of("garbage", during, monitor, set())[::2] == (0, 0)

    # the rest of the stack lost no tick to any of them
    for name in VICTIMS:
        ticks = sorted(t for t, c in monitor.commits.items() if t >= 0 and c["received_at"] > events[name]["killed_at"])
        others, own, _ = cost_of(name, ticks[:25], monitor, recorded_ticks(summary["recordings"]))
        assert others == 0, (name, others)

    # a restarted recorder starts a new file: the first is read up to its last whole chunk, the second whole
    first, second = summary["recordings"]
    assert second.endswith("session-1.mcap")
    assert len(Session(first).read_all()[0]) > 100
    messages, error = Session(second).read_all()
    assert error is None and len(messages) > 100


def test_a_quiet_span_that_an_upstream_producer_caused_is_that_ones_outage():
    from maopose.monitor import UPSTREAM, Outages, down_text
    outages = Outages(stale_s=0.5)
    for t in (0.0, 0.1):  # everyone producing
        outages.seen("world", t, UPSTREAM["world"])
        outages.seen("agent 0", t, UPSTREAM["agent"])
    assert down_text(outages.down(2.9)) == "world down 2.8 s"   # the agent is quiet because of it
    outages.seen("world", 3.0, UPSTREAM["world"])      # the world was down 2.9 s ...
    assert outages.down(3.05) == {}                    # the agent, not yet planned again, catches up
    outages.seen("agent 0", 3.1, UPSTREAM["agent"])    # ... so the agent had nothing to plan for
    for t in (3.4, 3.8, 4.2, 4.6, 5.0):
        outages.seen("world", t, UPSTREAM["world"])
    outages.seen("agent 0", 5.0, UPSTREAM["agent"])    # but this quiet span, the world up, is its own
    assert set(outages.summary(5.0)) == {"world", "agent 0"}
    assert outages.summary(5.0)["agent 0"]["count"] == 1 and outages.summary(5.0)["world"]["count"] == 1


def test_the_monitor_counts_each_tick_once_when_its_commit_is_repeated_and_shows_the_last_ticks():
    from types import SimpleNamespace
    from maopose.monitor import Monitor
    bus = SimpleNamespace(keys=SimpleNamespace(commit="c", eval="e", pose3d="p", truth="t", drones="d"),
                          watch_alive=lambda *a: None, subscribe=lambda *a: None)
    monitor = Monitor(bus, rate_hz=10.0)

    def commit(tick, fallbacks=(), missed=False):
        monitor._on_commit("c", dict(tick=tick, capture_ns=tick * 10**8, targets=[0, 1], fallbacks=list(fallbacks),
                                     commit_ns=tick * 10**8 + 10**7, consensus_s=0.002, plan_s=np.zeros(2),
                                     encode_s=np.zeros(2), deadline_missed=missed, next_capture_ns=0, last=False))
    commit(-1)
    for tick in range(120):
        commit(tick, fallbacks=[1] if tick == 7 else [], missed=tick == 7)
        monitor._on_eval("e", dict(tick=tick, mpjpe_mm=100.0 if tick < 70 else 50.0, target_mpjpe_mm=None,
                                   viewpoints=[0, 1]))
    commit(119, fallbacks=[0, 1], missed=True)   # the coordinator repeated its last commit
    assert monitor.ticks() == 120 and monitor.last_commit_at() == monitor.commits[119]["received_at"]
    line = monitor.status_line()
    assert line.startswith("tick    119") and "fallbacks 3  misses 2" in line
    assert "MPJPE   50.0 mm" in line        # the last 50 ticks' mean, not the run's


def children(pid):
    """The processes whose parent is `pid`, from /proc."""
    found = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/stat") as f:
                # the field after the command's closing parenthesis: state, then the parent's pid
                if entry.isdigit() and int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry))
        except (OSError, IndexError, ValueError):
            continue
    return found


def test_a_maopose_up_killed_with_sigkill_leaves_no_service_running():
    up = subprocess.Popen([sys.executable, "-m", "maopose.cli", "up", "--seconds", "60", "--quiet"], cwd=ROOT,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while len(children(up.pid)) < 4 and time.monotonic() < deadline:   # world, coordinator, fusion, agents
        time.sleep(0.2)
    services = children(up.pid)
    assert len(services) >= 4, services
    up.kill()
    up.wait()
    deadline = time.monotonic() + 30
    while any(os.path.exists(f"/proc/{pid}") for pid in services) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [pid for pid in services if os.path.exists(f"/proc/{pid}")]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"{len(left)} services ran on after maopose up was killed"


def test_a_service_that_dies_at_every_start_stops_the_run_in_one_line_naming_it():
    started = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "maopose.cli", "up", "--seconds", "60", "--quiet"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, MAOPOSE_FUSION_DEADLINE_MS="80ms"))
    took_s = time.monotonic() - started
    assert out.returncode == 1, out.stderr
    errors = [line for line in out.stderr.splitlines() if line.startswith("maopose: error:")]
    assert len(errors) == 1 and out.stderr.strip().splitlines()[-1] == errors[0]
    assert errors[0].startswith("maopose: error: service fusion died 3 times in a row") and \
        "MAOPOSE_FUSION_DEADLINE_MS='80ms': expected a number" in errors[0], errors[0]
    assert out.stderr.count("service fusion exited with code 2; restarting it") == 2
    assert took_s < 60, took_s  # not a timing: it must stop well before --seconds would have


def test_a_service_killed_behind_a_delayed_link_is_restarted_and_the_run_reports_its_link():
    """With --link-delay-ms the backbones and agents sit behind a second router; one killed there is
    restarted onto it, and the summary still reports the link (its relay is not confused with the
    log lines the supervisor reads)."""
    killed = {}

    def on_start(stack, monitor):
        def go():
            while monitor.ticks() < 15:
                time.sleep(0.02)
            killed["at"] = time.monotonic()
            os.kill(stack.procs["backbone-1"].pid, 9)
            while monitor.outages.last.get("backbone 1", 0.0) < killed["at"] and time.monotonic() - killed["at"] < 30:
                time.sleep(0.05)
            killed["back"] = monitor.outages.last.get("backbone 1", 0.0) > killed["at"]
            done.set()
        threading.Thread(target=go, daemon=True).start()

    done = threading.Event()
    summary, _ = run(StackOptions(policy=SHIPPED, rate=10, zenoh_mode="client", link_delay_ms=2.0), stop=done,
                     on_start=on_start)
    assert killed["back"] and summary["restarts"] == {"backbone-1": 1}
    assert summary["link"]["delay_ms"] == 2.0 and summary["link"]["chunks"] > 0


@pytest.mark.slow
def test_a_short_soak_samples_every_service_and_reports_growth(tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, "-m", "maopose.cli", "bench", "soak", "--minutes", "0.3", "--policy", "fixed",
                        "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads(out.read_text())
    assert {"rss_growth", "fd_growth", "misses", "fallbacks"} <= set(result)
    assert {"world", "fusion", "recorder", "coordinator", "up"} <= set(result["by_service"])
    assert len(result["by_service"]["world"]["rss_mb"]) >= 2 and result["ticks"] > 100
    assert abs(result["rss_growth"]) < 0.5
