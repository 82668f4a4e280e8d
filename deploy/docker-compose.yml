# The daemon with Prometheus scraping it:  docker compose -f deploy/docker-compose.yml up --build
# First:  cp deploy/tokens.example.toml deploy/tokens.toml  (and put real secrets in it), and write the
# metrics token alone into deploy/prometheus.token. Without tokens the daemon would bind loopback only
# inside its container and be unreachable.
services:
  deeptrack:
    build: ..
    image: deeptrack:latest
    ports:
      - "8080:8080"
    environment:
      DEEPTRACK_LOG_FORMAT: json
      DEEPTRACK_AUTH_TOKENS_FILE: /app/secrets/tokens.toml
    volumes:
      - ./tokens.toml:/app/secrets/tokens.toml:ro
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:latest
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus.token:/etc/prometheus/deeptrack.token:ro
    ports:
      - "9090:9090"
    depends_on:
      - deeptrack
