# Prometheus for the compose topology: every replica's /metrics, found by DNS (compose's DNS returns one A record
# per replica of the service), so scaling needs no change here.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: speechmesh
    metrics_path: /metrics
    # With SPEECHMESH_API_KEYS set, /metrics needs a key too: uncomment and mount the key as a file.
    # authorization:
    #   credentials_file: /etc/prometheus/speechmesh_api_key
    dns_sd_configs:
      - names: [speechmesh]
        type: A
        port: 8000
        refresh_interval: 10s

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
