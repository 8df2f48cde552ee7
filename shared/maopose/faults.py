"""`maopose bench faults`: services of a running stack killed one after another with SIGKILL, each
restarted by `maopose up`'s supervisor, and what that cost: how long until the service produced
again, the ticks the rest of the stack lost meanwhile, the ticks the service itself lost, and the
deadline misses around it."""

import os
import signal
import tempfile
import threading
import time
from pathlib import Path

from .plumbing import schema
from .record.session import Session
from .stack import run

# the processes killed, in this order, and how each one's output is seen on the bus (Monitor.outages)
VICTIMS = {"fusion": "fusion", "backbone-1": "backbone 1", "agent-2": "agent 2", "recorder": None,
           "coordinator": "coordinator"}
SETTLE_TICKS = 30        # ticks before the first kill and between one kill and the next
GIVE_UP_S = 20.0         # a service not producing again this long after its kill: recovery_s is None


def recorded_ticks(paths):
    """The ticks whose commit is in any of the recordings (a killed recorder's file read to its last
    whole chunk)."""
    ticks = set()
    for path in paths:
        if not Path(path).is_file():
            continue
        messages, _ = Session(path).read_all()
        for m in messages:
            if m.topic.endswith("/commit"):
                ticks.add(schema.decode("commit", m.data)["tick"])
    return ticks


def kill_each(stack, monitor, events, done):
    """Kill every VICTIMS process in turn (as an outside cause would: the supervisor restarts it),
    waiting for it to produce again and for SETTLE_TICKS more ticks before the next."""
    try:
        for name, producer in VICTIMS.items():
            start = monitor.ticks()
            while monitor.ticks() < start + SETTLE_TICKS:
                time.sleep(0.02)
            before = stack.procs[name]
            killed_at = time.monotonic()
            last_tick = max(monitor.commits)
            os.kill(stack.procs[name].pid, signal.SIGKILL)
            back_at = None
            while time.monotonic() - killed_at < GIVE_UP_S:
                time.sleep(0.01)
                if producer is None:  # the recorder: its liveliness token is back
                    joined = monitor.joined.get(("recorder", "0"), [])
                    back_at = next((t for t in joined if t > killed_at), None)
                else:
                    seen = monitor.outages.last.get(producer, 0.0)
                    back_at = seen if seen > killed_at else None
                if back_at is not None:
                    break
            restarted_at = stack.started_at[name] if stack.procs[name] is not before else None
            events[name] = {"killed_at": killed_at, "back_at": back_at, "last_tick": last_tick,
                            "restarted_at": restarted_at}
        start = monitor.ticks()
        while monitor.ticks() < start + SETTLE_TICKS:
            time.sleep(0.02)
    except Exception as exc:  # for the caller to raise: this runs on a thread of its own
        events["error"] = exc
    finally:
        done.set()


def _window_ticks(monitor, since, until):
    """The ticks whose commit came in [since, until)."""
    return sorted(t for t, c in monitor.commits.items() if t >= 0 and since <= c["received_at"] < until)


def cost_of(name, ticks, monitor, recorded):
    """(ticks the rest of the stack lost, ticks `name` itself lost, deadline misses) over `ticks`."""
    if not ticks:
        return 0, 0, 0
    uncommitted = [t for t in range(ticks[0], ticks[-1] + 1) if t not in monitor.commits]
    unfused = [t for t in ticks if t not in monitor.pose3d]
    if name == "fusion":
        own = unfused
    elif name == "recorder":
        own = [t for t in ticks if t not in recorded]
    elif name == "coordinator":  # its own output is the commits: the ticks it did not commit
        own = uncommitted
    elif name.startswith("backbone-"):
        camera = int(name.split("-")[1])
        own = [t for t in ticks if camera not in monitor.views.get(t, ())]
    else:  # an agent
        agent = int(name.split("-")[1])
        own = [t for t in ticks if agent in monitor.commits[t]["fallbacks"]]
    others = (0 if name == "coordinator" else len(uncommitted)) + (0 if name == "fusion" else len(unfused))
    misses = sum(bool(monitor.commits[t]["deadline_missed"]) for t in ticks)
    return others, len(own), misses


def bench_faults(args):
    """Each of VICTIMS killed mid-run at --rate (10 Hz by default) under the supervisor:
    {"<service>": {"ticks_lost", "recovery_s", "misses", "restart_s", "own_ticks_lost"}}."""
    options = args.stack_options
    options.seconds = options.frames = None
    options.layout = "per-camera"  # the victims are one camera's backbone and another's agent
    options.record = str(Path(tempfile.mkdtemp(prefix="maopose-faults-")) / "session.mcap")
    events, done, seen = {}, threading.Event(), {}

    def on_start(stack, monitor):
        seen["monitor"] = monitor
        threading.Thread(target=kill_each, args=(stack, monitor, events, done), daemon=True).start()

    summary, _ = run(options, stop=done, on_start=on_start)
    if "error" in events:
        raise events["error"]
    monitor = seen["monitor"]
    recorded = recorded_ticks(summary.get("recordings", []))
    result = {}
    victims = [n for n in VICTIMS if n in events]
    kills = [events[n]["killed_at"] for n in victims] + [float("inf")]
    for i, name in enumerate(victims):
        e = events[name]
        ticks = _window_ticks(monitor, e["killed_at"], kills[i + 1])
        others, own, misses = cost_of(name, ticks, monitor, recorded)
        since_kill = {k: None if e[k] is None else round(e[k] - e["killed_at"], 3) for k in ("back_at", "restarted_at")}
        result[name] = {"ticks_lost": others, "own_ticks_lost": own, "misses": misses,
                        "recovery_s": since_kill["back_at"], "restart_s": since_kill["restarted_at"]}
    return {**result, "run": {"ticks": summary["ticks"], "rate_hz": summary["rate_hz"],
                              "deadline_misses": summary["deadline_misses"], "restarts": summary["restarts"],
                              "outages": summary["outages"], "recordings": summary.get("recordings", [])},
            "note": f"each service SIGKILLed in turn, {SETTLE_TICKS} ticks after the last one produced again, and "
                    "restarted by maopose up's supervisor. recovery_s: the kill to the service's next output (a "
                    "3D pose; a camera's view in one; an agent's plan; the recorder's liveliness token; a commit); "
                    "restart_s: the kill to the new process; ticks_lost: ticks from the kill to the next kill "
                    "that the rest of the stack did not commit or fuse; own_ticks_lost: those the service itself "
                    "produced nothing for (a recorder: ticks in neither file)"}
