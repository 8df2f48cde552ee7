apiVersion: 1
providers:
  - name: maopose
    folder: MAO-Pose
    type: file
    allowUiUpdates: true
    options:
      path: /var/lib/grafana/dashboards
