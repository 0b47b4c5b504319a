# The Prometheus of docker-compose.yml; the dashboard refers to it by this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: fedvru-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
