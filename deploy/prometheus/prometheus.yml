# Prometheus scraping deeptrack with a bearer token of the metrics role (deploy/tokens.example.toml),
# with the recording and alert rules of rules.yml. tests/monitoring.rs runs this file (its target,
# token and rule paths pointed at a test daemon) in a real Prometheus.
global:
  scrape_interval: 5s
  evaluation_interval: 15s
rule_files:
  - /etc/prometheus/rules.yml
scrape_configs:
  - job_name: deeptrack
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/deeptrack.token
    static_configs:
      - targets: ["deeptrack:8080"]
