global:
  scrape_interval: 5s
scrape_configs:
  - job_name: deeptrack
    static_configs:
      - targets: ["deeptrack:8080"]
