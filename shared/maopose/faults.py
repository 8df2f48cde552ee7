"""`maopose bench faults`: services of a running stack killed one after another with SIGKILL, each
restarted by `maopose up`'s supervisor, and what that cost: how long until the service produced
again, the ticks the rest of the stack lost meanwhile, the ticks the service itself lost, and the
deadline misses around it. Then a burst of bad messages on every key the services read, from a
stranger's session, and what that cost."""

import os
import random
import signal
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from .fuzz import good_fields
from .plumbing import schema
from .plumbing.bus import zenoh_config
from .plumbing.keys import Keys
from .record.session import Session
from .stack import run

# the processes killed, in this order, and how each one's output is seen on the bus (Monitor.outages)
VICTIMS = {"fusion": "fusion", "backbone-1": "backbone 1", "agent-2": "agent 2", "recorder": None,
           "coordinator": "coordinator", "world": "world"}
SETTLE_TICKS = 30        # ticks before the first kill and between one kill and the next
GIVE_UP_S = 20.0         # a service not producing again this long after its kill: recovery_s is None
GARBAGE_S = 5.0          # how long the burst of bad messages lasts
GARBAGE_ROUNDS_HZ = 20   # rounds of it a second: one bad message on every key the services read in each


def recorded_ticks(paths):
    """The ticks whose commit is in any of the recordings (a killed recorder's file read to its last
    whole chunk). A bad message the recorder kept as it came is no tick."""
    ticks = set()
    for path in paths:
        if not Path(path).is_file():
            continue
        messages, _ = Session(path).read_all()
        for m in messages:
            if m.topic.endswith("/commit"):
                try:
                    ticks.add(schema.decode("commit", m.data)["tick"])
                except schema.BadMessage:
                    continue
    return ticks


def settle(monitor):
    start = monitor.ticks()
    while monitor.ticks() < start + SETTLE_TICKS:
        time.sleep(0.02)


def kill_each(stack, monitor, events, done, held_s=None):
    """Kill every VICTIMS process in turn (as an outside cause would: the supervisor restarts it),
    waiting for it to produce again and for SETTLE_TICKS more ticks before the next; then the
    garbage burst (events["garbage"]). `held_s`: {name: seconds} the supervisor waits before it
    restarts that one (as a slow machine would), so that its outage lasts."""
    try:
        for name, producer in VICTIMS.items():
            settle(monitor)
            before = stack.procs[name]
            killed_at = time.monotonic()
            last_tick = max(monitor.commits)
            if name in (held_s or {}):
                stack.held.add(name)
                threading.Timer(held_s[name], stack.held.discard, (name,)).start()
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
        settle(monitor)
        events["garbage"] = garbage_burst(stack)
        settle(monitor)
    except Exception as exc:  # for the caller to raise: this runs on a thread of its own
        events["error"] = exc
    finally:
        done.set()


def fixed_bad_payloads(kind):
    """Bad payloads for a key that carries `kind`, made once: a good message of another kind and a
    good one of a wrong schema version; and the good one, for bad_payload() to cut short."""
    good = schema.encode(kind, **good_fields(kind))
    other = next(k for k in schema.SPECS if k != kind)
    wrong_version = good.replace(b"\xa1v\x01", b"\xa1v\x7f", 1)   # msgpack's "v": 1 made 127
    return good, [schema.encode(other, **good_fields(other)), wrong_version]


def bad_payload(good, fixed, rng):
    """One of: random bytes, `good` cut short, one of `fixed`."""
    return rng.choice([rng.randbytes(rng.randrange(0, 512)), good[:rng.randrange(0, len(good))], *fixed])


def garbage_burst(stack, seconds=GARBAGE_S, seed=0):
    """Bad messages on every key the services read, and bad plan and state requests to their
    queryables, GARBAGE_ROUNDS_HZ rounds a second for `seconds`, from a zenoh client of the router
    (a stranger on the rig's network): {"sent", "started_at", "ended_at"}."""
    keys, cameras, rng = Keys(stack.o.prefix), range(stack.o.cameras), random.Random(seed)
    topics = [keys.truth, keys.commit, keys.pose3d, keys.quality, keys.eval, keys.drones] + [
        key(i) for i in cameras for key in (keys.frame, keys.pose2d, keys.feature, keys.ready, keys.planned)]
    queries = [keys.plan(i) for i in cameras] + [keys.world_state]
    made = {key: fixed_bad_payloads(keys.kind_of(key)) for key in topics}
    session = zenoh.open(zenoh_config("client", connect=stack.endpoint))
    block = zenoh.CongestionControl.BLOCK   # none dropped on the way: each one reaches its readers
    sent, started_at = 0, time.monotonic()
    try:
        while time.monotonic() - started_at < seconds:
            round_at = time.monotonic()
            for key in topics:
                session.put(key, bad_payload(*made[key], rng), congestion_control=block)
            for key in queries:  # the replies (errors) are not waited for
                session.get(key, payload=rng.randbytes(rng.randrange(1, 64)), timeout=0.05)
            sent += len(topics) + len(queries)
            time.sleep(max(0.0, 1 / GARBAGE_ROUNDS_HZ - (time.monotonic() - round_at)))
    finally:
        session.close()
    return {"sent": sent, "started_at": started_at, "ended_at": time.monotonic()}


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
    elif name == "world":  # the source: a tick it did not capture has no view to fuse
        own = unfused
    elif name == "garbage":  # a stranger's messages: all that is lost is the rest's
        own = []
    elif name.startswith("backbone-"):
        camera = int(name.split("-")[1])
        own = [t for t in ticks if camera not in monitor.views.get(t, ())]
    else:  # an agent
        agent = int(name.split("-")[1])
        own = [t for t in ticks if agent in monitor.commits[t]["fallbacks"]]
    others = (0 if name == "coordinator" else len(uncommitted)) + (0 if name in ("fusion", "world") else len(unfused))
    misses = sum(bool(monitor.commits[t]["deadline_missed"]) for t in ticks)
    return others, len(own), misses


def bench_faults(args):
    """Each of VICTIMS killed mid-run at --rate (10 Hz by default) under the supervisor:
    {"<service>": {"ticks_lost", "recovery_s", "misses", "restart_s", "own_ticks_lost"}}; then the
    garbage burst: {"garbage": {"sent", "counted", "ticks", "ticks_lost", "misses", "fallbacks"}}."""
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
    kills = [events[n]["killed_at"] for n in victims] + [events["garbage"]["started_at"]]
    for i, name in enumerate(victims):
        e = events[name]
        ticks = _window_ticks(monitor, e["killed_at"], kills[i + 1])
        others, own, misses = cost_of(name, ticks, monitor, recorded)
        since_kill = {k: None if e[k] is None else round(e[k] - e["killed_at"], 3) for k in ("back_at", "restarted_at")}
        result[name] = {"ticks_lost": others, "own_ticks_lost": own, "misses": misses,
                        "recovery_s": since_kill["back_at"], "restart_s": since_kill["restarted_at"]}
    garbage = events["garbage"]
    ticks = _window_ticks(monitor, garbage["started_at"], garbage["ended_at"])
    others, _, misses = cost_of("garbage", ticks, monitor, recorded)
    result["garbage"] = {"sent": garbage["sent"], "counted": summary["bad_messages"], "ticks": len(ticks),
                         "ticks_lost": others, "misses": misses,
                         "fallbacks": sum(len(monitor.commits[t]["fallbacks"]) for t in ticks)}
    return {**result, "run": {"ticks": summary["ticks"], "rate_hz": summary["rate_hz"],
                              "deadline_misses": summary["deadline_misses"], "restarts": summary["restarts"],
                              "outages": summary["outages"], "recordings": summary.get("recordings", [])},
            "note": f"each service SIGKILLed in turn, {SETTLE_TICKS} ticks after the last one produced again, and "
                    "restarted by maopose up's supervisor. recovery_s: the kill to the service's next output (a "
                    "3D pose; a camera's view in one; an agent's plan; the recorder's liveliness token; a commit; the "
                    "world's truth); "
                    "restart_s: the kill to the new process; ticks_lost: ticks from the kill to the next kill "
                    "that the rest of the stack did not commit or fuse; own_ticks_lost: those the service itself "
                    "produced nothing for (a recorder: ticks in neither file). garbage: "
                    f"{GARBAGE_S:.0f} s of bad messages on every key the services read and bad requests to their "
                    f"queryables, {GARBAGE_ROUNDS_HZ} rounds a second, from a client of the router; counted: "
                    "the bad messages the services counted (one message, several readers)"}
