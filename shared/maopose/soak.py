"""`maopose bench soak`: the stack at 10 Hz with the recorder on for --minutes, the memory and open
files of every service sampled each minute, so that a run that grows shows it."""

import os
import tempfile
import threading
import time
from pathlib import Path

from .stack import run

SETTLE_MINUTES = 5     # growth is measured from here (start-up caches, the first recording chunks)


def process_memory(pid):
    """(resident set size in bytes, open file descriptors) of a process, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            rss_kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        return rss_kb * 1024, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration):
        return None


def sample(stack):
    """{service: (rss_bytes, fds)} of every service process alive, and of this process ("up")."""
    out = {"up": process_memory(os.getpid())}
    for name, proc in stack.procs.items():
        out[name] = process_memory(proc.pid)
    return {k: v for k, v in out.items() if v is not None}


def growth(samples, since_minute):
    """(RSS growth as a fraction, fd growth) of the sum over services from `since_minute` to the end."""
    start = samples[min(since_minute, len(samples) - 1)]
    end = samples[-1]
    rss = sum(v[0] for v in start.values())
    return (sum(v[0] for v in end.values()) - rss) / rss, sum(v[1] for v in end.values()) - sum(
        v[1] for v in start.values())


def bench_soak(args):
    """{"rss_growth", "fd_growth", "misses", "fallbacks", "minutes", "by_service"}: growth from minute
    SETTLE_MINUTES (or a third of the run, if shorter) to the end."""
    options = args.stack_options
    minutes = args.minutes or 30.0
    options.seconds, options.frames = None, None
    options.record = options.record or str(Path(tempfile.mkdtemp(prefix="maopose-soak-")) / "session.mcap")
    samples, done = [], threading.Event()

    def on_start(stack, monitor):
        def every_minute():
            started = time.monotonic()
            while not done.is_set():
                samples.append(sample(stack))
                if time.monotonic() - started >= minutes * 60:
                    done.set()
                    return
                done.wait(min(60.0, minutes * 60 - (time.monotonic() - started)))
        threading.Thread(target=every_minute, daemon=True).start()

    summary, _ = run(options, stop=done, on_start=on_start)
    since = min(SETTLE_MINUTES, max(1, len(samples) // 3))
    rss_growth, fd_growth = growth(samples, since)
    services = sorted(set().union(*samples))
    return {"rss_growth": rss_growth, "fd_growth": fd_growth, "misses": summary["deadline_misses"],
            "fallbacks": summary["fallbacks"], "minutes": minutes, "since_minute": since, "ticks": summary["ticks"],
            "restarts": summary["restarts"], "recordings": summary.get("recordings", []),
            "by_service": {s: {"rss_mb": [round(m[s][0] / 2**20, 1) if s in m else None for m in samples],
                               "fds": [m[s][1] if s in m else None for m in samples]} for s in services},
            "note": "RSS and open file descriptors of every service process (and maopose up itself, the router) "
                    "sampled at the start and each minute; growth from minute since_minute to the end, summed "
                    "over the services; the recorder writes the whole run"}
