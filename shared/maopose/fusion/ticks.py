"""Fusion's tick buffer: the 2D views of each tick and its truth as they arrive, and which ticks
are due to be fused (every expected view in, or the deadline passed)."""

import threading


class TickViews:
    """2D poses by tick and camera, and the truth by tick, as they arrive. A view wakes the waiter
    only when it is its tick's first (the tick's deadline starts) or completes the `expected`
    cameras (set by the waiter): the views between change nothing it would do, and each wake-up of a
    process costs more than its work."""

    def __init__(self, expected=()):
        self.cond = threading.Condition()
        self.views, self.truth, self.capture_ns = {}, {}, {}
        self.expected = set(expected)

    def add_view(self, m):
        with self.cond:
            views = self.views.setdefault(m["tick"], {})
            views[m["camera"]] = m
            self.capture_ns.setdefault(m["tick"], m["capture_ns"])
            if len(views) == 1 or self.expected <= views.keys():
                self.cond.notify_all()

    def add_truth(self, m):
        with self.cond:
            self.truth[m["tick"]] = (m["joints_cm"], m["valid"])
            self.cond.notify_all()


def due_ticks(views, capture_ns, last_fused, expected, captured_before_ns):
    """The ticks after `last_fused` to fuse now, in order: each has a view from every `expected`
    camera or was captured before `captured_before_ns` (its deadline passed); the first tick that
    is neither holds back the later ones. A later tick's views do not make a tick due: views from
    different backbones may arrive out of order (free-running, the next tick's first view can come
    before this tick's last)."""
    due = []
    for t in sorted(t for t in views if t > last_fused):
        if not (views[t] and expected <= set(views[t])) and capture_ns[t] >= captured_before_ns:
            break
        due.append(t)
    return due


# the longest fusion's loop sleeps with nothing due: how soon it sees a stop or a backbone that left
IDLE_WAIT_S = 0.1


def wait_s(capture_ns, last_fused, deadline_ns, now):
    """How long fusion may sleep before a tick's deadline passes: until the oldest unfused tick's
    capture plus the deadline (a view's arrival wakes it sooner), IDLE_WAIT_S at most. Waking only
    then, not on a short poll, spared fusion 200 wake-ups a second."""
    waiting = [c for t, c in capture_ns.items() if t > last_fused]
    if not waiting:
        return IDLE_WAIT_S
    return min(max(0.0, (min(waiting) + deadline_ns - now) / 1e9), IDLE_WAIT_S)
