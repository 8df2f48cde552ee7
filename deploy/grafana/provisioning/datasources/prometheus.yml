apiVersion: 1
datasources:
  - name: Prometheus
    uid: maopose-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 2s
