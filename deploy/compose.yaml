# speechmesh behind nginx, with Prometheus and Grafana:
#   docker compose -f deploy/compose.yaml up --build
# REST: http://localhost:8080   gRPC: localhost:50051   Prometheus: http://localhost:9090   Grafana: http://localhost:3000
# Replicas: SPEECHMESH_REPLICAS=4 docker compose -f deploy/compose.yaml up -d (then restart nginx; deploy/README.md).

x-python-probe: &readyz
  # The image has no curl; the probe is Python's urllib, as the image's own HEALTHCHECK is.
  test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 120s

services:
  speechmesh:
    build:
      context: ..
      dockerfile: Dockerfile
    image: speechmesh:${SPEECHMESH_TAG:-0.1.0}  # the image `docker compose build` makes
    deploy:
      replicas: ${SPEECHMESH_REPLICAS:-2}
      resources:
        limits:
          cpus: "${SPEECHMESH_CPUS:-2}"
          memory: 4G
    environment:
      # Every setting is a SPEECHMESH_* variable (service/speechmesh/server/settings.py).
      # Workers: one per CPU the replica may use (os.cpu_count() inside a container sees the host's cores).
      SPEECHMESH_WORKERS: "${SPEECHMESH_CPUS:-2}"
      SPEECHMESH_API_KEYS: "${SPEECHMESH_API_KEYS:-}"
      SPEECHMESH_CORS_ORIGINS: "${SPEECHMESH_CORS_ORIGINS:-}"
      SPEECHMESH_QUEUE_LENGTH: "${SPEECHMESH_QUEUE_LENGTH:-64}"
      SPEECHMESH_REQUEST_TIMEOUT: "${SPEECHMESH_REQUEST_TIMEOUT:-60}"
      SPEECHMESH_GRACEFUL_SHUTDOWN_SECONDS: "30"
    expose:
      - "8000"
      - "50051"
    healthcheck: *readyz
    stop_grace_period: 40s  # above SPEECHMESH_GRACEFUL_SHUTDOWN_SECONDS: in-flight requests finish
    restart: unless-stopped

  nginx:
    image: nginxinc/nginx-unprivileged:1.27.3-alpine
    depends_on:
      speechmesh:
        condition: service_healthy  # nginx resolves the replicas when it starts
    volumes:
      - ./nginx/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
      - "50051:50051"
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v3.1.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.4.0
    depends_on:
      - prometheus
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/speechmesh.json
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:-admin}"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
