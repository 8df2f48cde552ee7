# Prometheus scraping every MAO-Pose service (each serves /metrics on port 9100 of its container).
# On several hosts, list each remote service by host:published-port instead (compose.yaml publishes
# world 9100, coordinator 9101, fusion 9102, recorder 9103, backbones 9110-9114, agents 9120-9124).
global:
  scrape_interval: 2s
  evaluation_interval: 2s

scrape_configs:
  - job_name: maopose
    static_configs:
      - targets: ["world:9100"]
        labels: {service: world}
      - targets: ["coordinator:9100"]
        labels: {service: coordinator}
      - targets: ["fusion:9100"]
        labels: {service: fusion}
      - targets: ["recorder:9100"]
        labels: {service: recorder}
      - targets: ["backbone-0:9100", "backbone-1:9100", "backbone-2:9100", "backbone-3:9100", "backbone-4:9100"]
        labels: {service: backbone}
      - targets: ["agent-0:9100", "agent-1:9100", "agent-2:9100", "agent-3:9100", "agent-4:9100"]
        labels: {service: agent}
