"""Fusion's tick buffer: the 2D views of each tick and its truth as they arrive, and which ticks
are due to be fused (every expected view in, or the deadline passed)."""

import threading


class TickViews:
    """2D poses by tick and camera, and the truth by tick, as they arrive."""

    def __init__(self):
        self.cond = threading.Condition()
        self.views, self.truth, self.capture_ns = {}, {}, {}

    def add_view(self, m):
        with self.cond:
            self.views.setdefault(m["tick"], {})[m["camera"]] = m
            self.capture_ns.setdefault(m["tick"], m["capture_ns"])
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
