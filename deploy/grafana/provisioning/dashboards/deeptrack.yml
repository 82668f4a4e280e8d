# Loads deploy/grafana/dashboards/*.json (mounted at /var/lib/grafana/dashboards) into Grafana.
apiVersion: 1
providers:
  - name: deeptrack
    folder: deeptrack
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
