# MAO-Pose on zenoh: a router, every service from one image, the recorder, Prometheus and Grafana.
#   docker compose up --build                                  the stack (5 cameras, learned agents)
#   docker compose --profile recording up                      + the recorder (sessions/, live Foxglove :8765)
#   docker compose --profile monitoring up                     + Prometheus :9090 and Grafana :3000
#   docker compose -f compose.yaml -f deploy/compose.onboard.yaml up   each backbone on board its agent
#   docker compose -f compose.yaml -f deploy/compose.tls.yaml up       the bus over TLS, with passwords
#   docker compose -f compose.yaml -f deploy/compose.secure.yaml up    a certificate per container, access control
#   docker compose -f compose.yaml -f deploy/compose.realtime.yaml up  SCHED_FIFO on the tick's path (docs/DEPLOY.md)
# Configuration by environment (or a .env file beside this one): MAOPOSE_SCENE, MAOPOSE_SEED,
# MAOPOSE_PEOPLE, MAOPOSE_DETECTOR, MAOPOSE_WORLD and MAOPOSE_DRONES (drones: MAOPOSE_WORLD=drones
# MAOPOSE_SCENE=street MAOPOSE_POLICY_CHECKPOINT=models/maopose-drones-5cam.pt), MAOPOSE_RATE,
# MAOPOSE_POLICY_CHECKPOINT, MAOPOSE_ROUTER, MAOPOSE_ROUTER_CONFIG,
# MAOPOSE_ZENOH_MODE, MAOPOSE_ZENOH_CONFIG (TLS: docs/DEPLOY.md), MAOPOSE_RT_PRIORITY (SCHED_FIFO for world,
# coordinator, backbones and agents; 0: off), MAOPOSE_SESSIONS (the recorder's folder on the host);
# for the build, MAOPOSE_BASE and MAOPOSE_TORCH_INDEX.
# Several hosts: docs/DEPLOY.md. The file is checked by tests/test_compose.py, which also starts
# every service's command below, with its environment, on this machine, and under a Docker engine
# by tests/test_docker.py (`make test-docker`).
name: maopose

x-service: &service
  image: ${MAOPOSE_IMAGE:-maopose:latest}
  build:
    context: .
    args:  # another base (CUDA's) and PyTorch in the image: docs/DEPLOY.md
      BASE: ${MAOPOSE_BASE:-python:3.11-slim}
      TORCH_INDEX: ${MAOPOSE_TORCH_INDEX:-}
  restart: unless-stopped
  cap_add: [SYS_NICE]  # SCHED_FIFO, where MAOPOSE_RT_PRIORITY asks for it
  depends_on:
    router:
      condition: service_started
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=2)"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 60s

x-environment: &environment
  MAOPOSE_ZENOH_MODE: ${MAOPOSE_ZENOH_MODE:-peer}
  MAOPOSE_ZENOH_CONNECT: ${MAOPOSE_ROUTER:-tcp/router:7447}
  MAOPOSE_ZENOH_CONFIG: ${MAOPOSE_ZENOH_CONFIG:-}
  MAOPOSE_METRICS_PORT: "9100"
  MAOPOSE_METRICS_HOST: 0.0.0.0   # Prometheus scrapes from its own container
  MAOPOSE_LOG_LEVEL: ${MAOPOSE_LOG_LEVEL:-INFO}
  MAOPOSE_SCENE: ${MAOPOSE_SCENE:-mafia}
  MAOPOSE_SEED: ${MAOPOSE_SEED:-0}
  MAOPOSE_PEOPLE: ${MAOPOSE_PEOPLE:-0}
  MAOPOSE_DOME: ${MAOPOSE_DOME:-hd}
  MAOPOSE_DETECTOR: ${MAOPOSE_DETECTOR:-}
  MAOPOSE_WORLD: ${MAOPOSE_WORLD:-dome}
  MAOPOSE_DRONES: ${MAOPOSE_DRONES:-}
  MAOPOSE_CAMERAS: "5"

x-realtime-environment: &realtime_environment  # the services a tick's commit waits for
  <<: *environment
  MAOPOSE_RT_PRIORITY: ${MAOPOSE_RT_PRIORITY:-0}

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/${MAOPOSE_ROUTER_CONFIG:-router.json5}:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

  world:
    <<: *service
    command: ["python", "-m", "services.world"]
    environment:
      <<: *realtime_environment
      MAOPOSE_IMAGES: ${MAOPOSE_IMAGES:-none}   # jpeg: render each camera's image (a pixel backbone reads it)
    ports: ["9100:9100"]

  coordinator:
    <<: *service
    command: ["python", "-m", "services.coordinator"]
    environment:
      <<: *realtime_environment
      MAOPOSE_POLICY: maopose=${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
      MAOPOSE_RATE: ${MAOPOSE_RATE:-10}
    ports: ["9101:9100"]

  fusion:
    <<: *service
    command: ["python", "-m", "services.fusion"]
    environment:
      <<: *environment
    ports: ["9102:9100"]

  backbone-0: &backbone
    <<: *service
    command: ["python", "-m", "services.backbone"]
    environment:
      <<: *realtime_environment
      MAOPOSE_BACKBONE_CAMERAS: "0"
      MAOPOSE_BACKEND: ${MAOPOSE_BACKEND:-sim}
    ports: ["9110:9100"]
  backbone-1:
    <<: *backbone
    environment:
      <<: *realtime_environment
      MAOPOSE_BACKBONE_CAMERAS: "1"
      MAOPOSE_BACKEND: ${MAOPOSE_BACKEND:-sim}
    ports: ["9111:9100"]
  backbone-2:
    <<: *backbone
    environment:
      <<: *realtime_environment
      MAOPOSE_BACKBONE_CAMERAS: "2"
      MAOPOSE_BACKEND: ${MAOPOSE_BACKEND:-sim}
    ports: ["9112:9100"]
  backbone-3:
    <<: *backbone
    environment:
      <<: *realtime_environment
      MAOPOSE_BACKBONE_CAMERAS: "3"
      MAOPOSE_BACKEND: ${MAOPOSE_BACKEND:-sim}
    ports: ["9113:9100"]
  backbone-4:
    <<: *backbone
    environment:
      <<: *realtime_environment
      MAOPOSE_BACKBONE_CAMERAS: "4"
      MAOPOSE_BACKEND: ${MAOPOSE_BACKEND:-sim}
    ports: ["9114:9100"]

  agent-0: &agent
    <<: *service
    command: ["python", "-m", "services.agent"]
    environment:
      <<: *realtime_environment
      MAOPOSE_AGENT: "0"
      MAOPOSE_POLICY: ${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
    ports: ["9120:9100"]
  agent-1:
    <<: *agent
    environment:
      <<: *realtime_environment
      MAOPOSE_AGENT: "1"
      MAOPOSE_POLICY: ${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
    ports: ["9121:9100"]
  agent-2:
    <<: *agent
    environment:
      <<: *realtime_environment
      MAOPOSE_AGENT: "2"
      MAOPOSE_POLICY: ${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
    ports: ["9122:9100"]
  agent-3:
    <<: *agent
    environment:
      <<: *realtime_environment
      MAOPOSE_AGENT: "3"
      MAOPOSE_POLICY: ${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
    ports: ["9123:9100"]
  agent-4:
    <<: *agent
    environment:
      <<: *realtime_environment
      MAOPOSE_AGENT: "4"
      MAOPOSE_POLICY: ${MAOPOSE_POLICY_CHECKPOINT:-models/maopose-5cam.pt}
    ports: ["9124:9100"]

  recorder:
    <<: *service
    profiles: ["recording"]
    command: ["python", "-m", "services.recorder"]
    environment:
      <<: *environment
      MAOPOSE_RECORD: /sessions/
      MAOPOSE_LIVE: "1"
      MAOPOSE_LIVE_HOST: 0.0.0.0
      MAOPOSE_LIVE_PORT: "8765"
    volumes:
      - ${MAOPOSE_SESSIONS:-./sessions}:/sessions
    ports: ["9103:9100", "8765:8765"]

  prometheus:
    image: prom/prometheus:v2.53.2
    profiles: ["monitoring"]
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports: ["9090:9090"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "-", "http://127.0.0.1:9090/-/healthy"]
      interval: 10s
      timeout: 3s
      retries: 3

  grafana:
    image: grafana/grafana:11.2.0
    profiles: ["monitoring"]
    restart: unless-stopped
    depends_on:
      prometheus:
        condition: service_healthy
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/maopose.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["3000:3000"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "-", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 3s
      retries: 3
