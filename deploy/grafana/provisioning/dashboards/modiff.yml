apiVersion: 1
providers:
  - name: modiff
    orgId: 1
    folder: MoDiff
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
