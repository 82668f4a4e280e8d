# The daemon with Prometheus scraping it:  docker compose -f deploy/docker-compose.yml up --build
services:
  deeptrack:
    build: ..
    image: deeptrack:latest
    ports:
      - "8080:8080"
    environment:
      DEEPTRACK_LOG_FORMAT: json
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:latest
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - deeptrack
