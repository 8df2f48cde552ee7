# The rig on a bus only it can write to, across containers and hosts: TLS with a certificate per
# container (each its own identity, MAOPOSE_IDENTITY) and the router's access control, as `maopose
# up --secure DIR` runs it on one machine (docs/DEPLOY.md, "A bus only the rig can write to"):
#   maopose certs certs --cameras 5 --host router      # and every other name the router is dialled by
#   docker compose -f compose.yaml -f deploy/compose.secure.yaml up
# The folder (MAOPOSE_CERTS, ./certs) is mounted at /certs; the router reads router-secure.json5 from
# it, which `maopose certs` writes with the access-control list. Checked by tests/test_compose.py.
x-secure: &secure
  MAOPOSE_SECURE: /certs
  MAOPOSE_ZENOH_MODE: client   # peers would link to each other, past the router's checks
  MAOPOSE_ZENOH_CONNECT: ${MAOPOSE_ROUTER:-tls/router:7447}
x-certs: &certs
  - ${MAOPOSE_CERTS:-./certs}:/certs:ro

services:
  router:
    volumes:
      - ${MAOPOSE_CERTS:-./certs}/router-secure.json5:/etc/zenoh/router.json5:ro
      - ${MAOPOSE_CERTS:-./certs}:/certs:ro
  world:
    environment: {<<: *secure, MAOPOSE_IDENTITY: world}
    volumes: *certs
  coordinator:
    environment: {<<: *secure, MAOPOSE_IDENTITY: coordinator}
    volumes: *certs
  fusion:
    environment: {<<: *secure, MAOPOSE_IDENTITY: fusion}
    volumes: *certs
  backbone-0:
    environment: {<<: *secure, MAOPOSE_IDENTITY: backbone-0}
    volumes: *certs
  backbone-1:
    environment: {<<: *secure, MAOPOSE_IDENTITY: backbone-1}
    volumes: *certs
  backbone-2:
    environment: {<<: *secure, MAOPOSE_IDENTITY: backbone-2}
    volumes: *certs
  backbone-3:
    environment: {<<: *secure, MAOPOSE_IDENTITY: backbone-3}
    volumes: *certs
  backbone-4:
    environment: {<<: *secure, MAOPOSE_IDENTITY: backbone-4}
    volumes: *certs
  agent-0:
    environment: {<<: *secure, MAOPOSE_IDENTITY: agent-0}
    volumes: *certs
  agent-1:
    environment: {<<: *secure, MAOPOSE_IDENTITY: agent-1}
    volumes: *certs
  agent-2:
    environment: {<<: *secure, MAOPOSE_IDENTITY: agent-2}
    volumes: *certs
  agent-3:
    environment: {<<: *secure, MAOPOSE_IDENTITY: agent-3}
    volumes: *certs
  agent-4:
    environment: {<<: *secure, MAOPOSE_IDENTITY: agent-4}
    volumes: *certs
  recorder:
    environment: {<<: *secure, MAOPOSE_IDENTITY: recorder}
    volumes: *certs
