"""`maopose up` keeps its service processes up, as compose's restart policy does for containers: a
service that exits or is killed while the run goes on is started again at once; one that keeps
dying soon after its start (a bad flag, a broken install) is started again after a growing pause,
and after a few such starts in a row the run stops with one line naming it and its last log lines.
A service that ends with exit code 0 has finished (the coordinator after --ticks) and stays down."""

import time

from .errors import ServiceFailed

QUICK_S = 10.0              # a process that dies this soon after its start did not get going
# the pause before the restart after the 1st and the 2nd quick death in a row; the 3rd stops the run
# (a service that dies at its start on 2 busy cores does so 1.5-4 s in: the run ends within 10 s)
BACKOFF_S = (0.0, 0.5)
LOG_LINES = 3               # distinct last lines of a failed service's log, in the line that stops the run


class Supervisor:
    """Restarts the processes of a Stack that died; `check()` once per turn of the run's loop."""

    def __init__(self, stack, telemetry=None, say=None):
        """`telemetry`: counts each restart (maopose_service_restarts_total{service}); `say(line)`:
        tells the user."""
        self.stack, self.telemetry, self.say = stack, telemetry, say or (lambda line: None)
        self.quick_deaths = {}   # name -> quick deaths in a row
        self.due = {}            # name -> monotonic time of its restart
        self.restarts = {}       # name -> restarts so far

    def check(self, now=None):
        with self.stack.lock:
            self._check(time.monotonic() if now is None else now)

    def _check(self, now):
        stack = self.stack
        for name, proc in stack.procs.items():
            code = proc.poll()
            if code is None or code == 0 or name in stack.held or name in self.due:
                continue
            quick = now - stack.started_at[name] < QUICK_S
            n = self.quick_deaths[name] = self.quick_deaths.get(name, 0) + 1 if quick else 1
            if quick and n > len(BACKOFF_S):
                tail = " | ".join(stack.log_tail(name, LOG_LINES)) or "(nothing logged)"
                raise ServiceFailed(f"service {name} died {n} times in a row within {QUICK_S:.0f} s of its start "
                                    f"(last exit code {code}): {tail} (logs in {stack.log_dir})")
            pause = BACKOFF_S[n - 1]
            self.due[name] = now + pause
            how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
            self.say(f"service {name} {how}; restarting it" + (f" in {pause:.1f} s" if pause else ""))
        for name, at in list(self.due.items()):
            if now >= at:
                del self.due[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                stack.restart(name, self.restarts[name])
                if self.telemetry:
                    self.telemetry.service_restarts.labels(service=name).inc()
