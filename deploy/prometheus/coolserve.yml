# Prometheus scrape config snippet for coolserve: add under `scrape_configs:` in prometheus.yml.
# The daemon serves /metrics on api.host:api.port (default 127.0.0.1:8090; bind api.host to the
# management address for a remote Prometheus). A scrape reads every GPU and the cooling unit
# once, so 5-15 s is a sensible interval (the cooling MPC decides every 60 s, mpc.sample_s).
- job_name: coolserve
  scrape_interval: 10s
  scrape_timeout: 8s
  metrics_path: /metrics
  static_configs:
    - targets: ["127.0.0.1:8090"]
      labels:
        rack: rack-01
# Next to DCGM exporter (default port 9400), for the GPU series it exports under DCGM_FI_* names:
# - job_name: dcgm
#   static_configs:
#     - targets: ["127.0.0.1:9400"]
