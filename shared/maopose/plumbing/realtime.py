"""What `--low-latency` does on Linux: keep the CPUs out of deep idle states while a run lasts (PM
QoS), and run the services on the tick's critical path under the real-time scheduler (SCHED_FIFO).

Idle states.

At 10 Hz every service sleeps ~90 ms between ticks; on a virtual machine whose idle CPUs halt, the
first message of a tick then finds cold caches and a descheduled CPU, and the same code takes 2-3x
longer. Writing 0 to /dev/cpu_dma_latency (and keeping the file open) asks the kernel for no idle
state with an exit latency: idle CPUs poll instead of halting. The kernel drops the request when the
file is closed, so nothing outlives the run. Real-time Linux tools (cyclictest, tuned's
latency-performance profile) do the same. It costs power: an idle CPU polls.

Real-time scheduling. On two cores the 13 processes of a tick wake at once; under the normal
scheduler fusion, the recorder or the monitor may hold a core while an agent's plan query waits.
A SCHED_FIFO thread runs as soon as it is woken, before every normal one (ROS 2's real-time guide
and PREEMPT_RT systems do the same for their control loops). The kernel's RT throttling
(sched_rt_runtime_us, 95% by default) keeps a runaway service from freezing the machine.
"""

import os
import struct
from contextlib import contextmanager

from ..errors import InputError

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


@contextmanager
def cpus_awake(enabled=True, path=CPU_DMA_LATENCY):
    """Within the block, idle CPUs poll instead of entering idle states (when `enabled`)."""
    if not enabled:
        yield
        return
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as exc:
        raise InputError(f"--low-latency: cannot open {path}: {exc.strerror} "
                         "(it needs Linux and root or CAP_SYS_ADMIN; run without --low-latency)") from None
    try:
        os.write(fd, struct.pack("i", 0))  # the kernel reads one native int: the latency bound in us
        yield
    finally:
        os.close(fd)


@contextmanager
def realtime_thread(priority):
    """Within the block, the calling thread runs under SCHED_FIFO at `priority` (0: unchanged)."""
    if not priority:
        yield
        return
    _set_fifo([0], priority)
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def check_realtime(priority):
    """Fail now, as a service would fail at its start, where SCHED_FIFO at `priority` is not allowed."""
    with realtime_thread(priority):
        pass


def run_realtime(priority):
    """SCHED_FIFO at `priority` (1-99) for every thread of this process (the pools numpy and torch
    started at import included) and every thread started afterwards, which inherit it: call it before
    the zenoh session opens. 0 leaves the scheduler alone."""
    if priority:
        _set_fifo([0] + [int(t) for t in os.listdir("/proc/self/task")], priority)


def _set_fifo(thread_ids, priority):
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        raise InputError(f"--rt-priority {priority}: expected {low}-{high} (or 0: the normal scheduler)")
    try:
        for thread_id in thread_ids:
            os.sched_setscheduler(thread_id, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        raise InputError(f"--rt-priority {priority}: cannot use SCHED_FIFO: {exc.strerror} "
                         "(it needs Linux and root or CAP_SYS_NICE; run with --rt-priority 0)") from None
