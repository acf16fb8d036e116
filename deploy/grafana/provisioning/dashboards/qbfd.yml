# Grafana dashboard provisioning: loads the qbfd dashboard from files.
# Copy to /etc/grafana/provisioning/dashboards/ and deploy/grafana/dashboards/*.json
# to the path below.
apiVersion: 1

providers:
  - name: qbfd
    folder: qbfd
    type: file
    disableDeletion: false
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/qbfd
      foldersFromFilesStructure: false
