# Loads deploy/grafana/dashboards/*.json (mounted at /var/lib/grafana/dashboards) into the
# folder "fedvru"; edits made in the UI are not written back, the JSON files stay the truth.
apiVersion: 1
providers:
  - name: fedvru
    folder: fedvru
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
