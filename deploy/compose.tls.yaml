# The bus over TLS with passwords and host A's access-control list (deploy/zenoh/*-tls.json5): the
# router listens on TLS only, every service joins it as a client with client-tls.json5, and the
# certificates in ./certs (MAOPOSE_CERTS) are mounted at /certs: ca.crt, router.crt and router.key
# (named for `router` and for the name host B dials), users.txt (user:password lines).
#   docker compose -f compose.yaml -f deploy/compose.tls.yaml up
# A second host: MAOPOSE_ROUTER_CONFIG=router-remote-tls.json5 (docs/DEPLOY.md). Checked by
# tests/test_compose.py, which runs both hosts with it.
x-tls: &tls
  environment:
    MAOPOSE_ZENOH_MODE: client  # peers would dial each other past the routers' checks, and be refused
    MAOPOSE_ZENOH_CONNECT: ${MAOPOSE_ROUTER:-tls/router:7447}
    MAOPOSE_ZENOH_CONFIG: /etc/maopose/client-tls.json5
  volumes:
    - ./deploy/zenoh/client-tls.json5:/etc/maopose/client-tls.json5:ro
    - ${MAOPOSE_CERTS:-./certs}:/certs:ro

services:
  router:
    volumes:
      - ./deploy/zenoh/${MAOPOSE_ROUTER_CONFIG:-router-tls.json5}:/etc/zenoh/router.json5:ro
      - ${MAOPOSE_CERTS:-./certs}:/certs:ro
  world: *tls
  coordinator: *tls
  fusion: *tls
  backbone-0: *tls
  backbone-1: *tls
  backbone-2: *tls
  backbone-3: *tls
  backbone-4: *tls
  agent-0: *tls
  agent-1: *tls
  agent-2: *tls
  agent-3: *tls
  agent-4: *tls
  recorder: *tls
