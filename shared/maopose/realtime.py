"""Keep the CPUs out of deep idle states while a run lasts (Linux PM QoS, `--low-latency`).

At 10 Hz every service sleeps ~90 ms between ticks; on a virtual machine whose idle CPUs halt, the
first message of a tick then finds cold caches and a descheduled CPU, and the same code takes 2-3x
longer. Writing 0 to /dev/cpu_dma_latency (and keeping the file open) asks the kernel for no idle
state with an exit latency: idle CPUs poll instead of halting. The kernel drops the request when the
file is closed, so nothing outlives the run. Real-time Linux tools (cyclictest, tuned's
latency-performance profile) do the same. It costs power: an idle CPU polls.
"""

import os
import struct
from contextlib import contextmanager

from .errors import InputError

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
