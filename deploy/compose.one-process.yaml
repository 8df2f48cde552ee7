# Every camera in one process: agent-0 runs the five agents and, on board, their backbones, in one
# pass a tick (`maopose up --agents-per-process 5 --onboard-backbone`); the other agent and backbone
# services are left out (they start only under the `per-camera` profile). On a host with few cores
# this is the fastest layout, in containers too (docs/BENCHMARKS.md, "The stack in containers").
#   docker compose -f compose.yaml -f deploy/compose.one-process.yaml up
# Prometheus still lists the left-out targets: they show as down, and agent-0 serves their stages.
# Checked by tests/test_compose.py, as compose.yaml is.
x-left-out: &left_out
  profiles: ["per-camera"]

services:
  agent-0:
    environment:
      MAOPOSE_AGENT: "0,1,2,3,4"
      MAOPOSE_AGENT_BACKBONE: ${MAOPOSE_BACKEND:-sim}
  coordinator:   # the agents' `ready` dates a tick: it reads none of the cameras' pose2d
    environment:
      MAOPOSE_BACKBONES_ON_BOARD: "1"
  agent-1: *left_out
  agent-2: *left_out
  agent-3: *left_out
  agent-4: *left_out
  backbone-0: *left_out
  backbone-1: *left_out
  backbone-2: *left_out
  backbone-3: *left_out
  backbone-4: *left_out
