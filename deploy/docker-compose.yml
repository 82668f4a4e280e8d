# The daemon with Prometheus (rules of deploy/prometheus/rules.yml) and Grafana (the deeptrack
# dashboard, provisioned):  docker compose -f deploy/docker-compose.yml up --build
# First:  cp deploy/tokens.example.toml deploy/tokens.toml  (and put real secrets in it), and write the
# metrics token alone into deploy/prometheus.token. The image refuses to start without tokens
# (auth.require_tokens): inside a container a loopback-only daemon would be unreachable.
# Grafana: http://localhost:3000 (admin / the GF_SECURITY_ADMIN_PASSWORD you set), dashboard "deeptrack".
services:
  deeptrack:
    build: ..
    image: deeptrack:latest
    ports:
      - "8080:8080"
    environment:
      DEEPTRACK_LOG_FORMAT: json
      DEEPTRACK_AUTH_TOKENS_FILE: /run/secrets/deeptrack_tokens
      # Prometheus scrapes it as deeptrack:8080 (names other than IP literals must be allowed)
      DEEPTRACK_AUTH_ALLOWED_HOSTS: '["deeptrack"]'
    secrets:
      - deeptrack_tokens
    read_only: true
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:v2.53.3
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules.yml:/etc/prometheus/rules.yml:ro
      - ./prometheus.token:/etc/prometheus/deeptrack.token:ro
    ports:
      - "9090:9090"
    depends_on:
      - deeptrack
  grafana:
    image: grafana/grafana:11.3.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GF_SECURITY_ADMIN_PASSWORD:?set GF_SECURITY_ADMIN_PASSWORD}
      GF_AUTH_ANONYMOUS_ENABLED: "false"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
secrets:
  deeptrack_tokens:
    file: ./tokens.toml
