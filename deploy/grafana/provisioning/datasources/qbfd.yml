# Grafana datasource provisioning for the qbfd dashboard.
# Copy to /etc/grafana/provisioning/datasources/ and set url to your Prometheus.
# The dashboard refers to this datasource by its uid: keep uid as it is.
apiVersion: 1

datasources:
  - name: qbfd Prometheus
    uid: qbfd-prometheus
    type: prometheus
    access: proxy
    url: http://localhost:9090
    isDefault: false
    editable: false
    jsonData:
      # the scrape interval of deploy/prometheus/prometheus.yml: $__rate_interval follows it
      timeInterval: 5s
