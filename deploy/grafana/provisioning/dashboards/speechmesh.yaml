apiVersion: 1
providers:
  - name: speechmesh
    folder: speechmesh
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
