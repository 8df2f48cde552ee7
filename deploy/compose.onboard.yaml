# Each camera's 2D backbone on board its agent, as the computer on a camera or a drone runs it: the
# agents take their frames and put the 2D poses and features on the bus themselves, and the backbone
# services are left out (they start only under the `backbone-services` profile).
#   docker compose -f compose.yaml -f deploy/compose.onboard.yaml up
# Prometheus still lists the backbone targets: they show as down, and each agent serves the
# backbone stage instead. Checked by tests/test_compose.py, as compose.yaml is.
x-onboard: &onboard
  environment:
    MAOPOSE_AGENT_BACKBONE: ${MAOPOSE_BACKEND:-sim}
x-left-out: &left_out
  profiles: ["backbone-services"]

services:
  backbone-0: *left_out
  backbone-1: *left_out
  backbone-2: *left_out
  backbone-3: *left_out
  backbone-4: *left_out
  coordinator:   # the agents' `ready` dates a tick: it reads none of the cameras' pose2d
    environment:
      MAOPOSE_BACKBONES_ON_BOARD: "1"
  agent-0: *onboard
  agent-1: *onboard
  agent-2: *onboard
  agent-3: *onboard
  agent-4: *onboard
