# Prometheus scraping deeptrack with a bearer token of the metrics role (deploy/tokens.example.toml).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: deeptrack
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/deeptrack.token
    static_configs:
      - targets: ["deeptrack:8080"]
