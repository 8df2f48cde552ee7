# SCHED_FIFO for the services a tick's commit waits for (world, coordinator, backbones, agents), as
# `maopose up --rt-priority` runs them.
#   docker compose -f compose.yaml -f deploy/compose.realtime.yaml up
# Where the kernel schedules real-time tasks by control group (cgroup v1 with a cpu.rt_runtime_us
# file in /sys/fs/cgroup/cpu/), a container runs SCHED_FIFO only within a real-time budget of its
# own: start dockerd with --cpu-rt-runtime=950000, and each service here takes 75 ms of every second
# (12 services, within the 950). Without the daemon's budget `up` fails with "failed to write
# 75000 ... cpu.rt_runtime_us: invalid argument"; without this file, MAOPOSE_RT_PRIORITY alone
# makes the services refuse to start ("cannot use SCHED_FIFO: Operation not permitted").
# Checked by tests/test_docker.py on such a host; on cgroup v2 it is not checked.
x-realtime: &realtime
  environment:
    MAOPOSE_RT_PRIORITY: ${MAOPOSE_RT_PRIORITY:-50}
  cpu_rt_runtime: 75000

services:
  world: *realtime
  coordinator: *realtime
  backbone-0: *realtime
  backbone-1: *realtime
  backbone-2: *realtime
  backbone-3: *realtime
  backbone-4: *realtime
  agent-0: *realtime
  agent-1: *realtime
  agent-2: *realtime
  agent-3: *realtime
  agent-4: *realtime
