# Prometheus for the compose cluster: docker compose --profile monitoring up -d, then
# http://127.0.0.1:9090 (TD3FD_PROMETHEUS_PORT). It scrapes every replay server, learner and
# actor instance; the actors, however many --scale makes, by the compose DNS name of their
# service. The replay server's and the learner's /metrics want mTLS and the token (compose's
# defaults): Prometheus presents the operator's certificate (client only) and reads the token from
# the file its container writes at start. An actor holds no server certificate: its /metrics
# answers plain HTTP, without the token, on the compose network.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - /etc/prometheus/td3fd-rules.yml

scrape_configs:
  - job_name: replay-server
    scheme: https
    authorization:
      credentials_file: /tmp/td3fd-token
    tls_config:
      ca_file: /data/tls/ca.crt
      cert_file: /data/tls/tls.crt
      key_file: /data/tls/tls.key
    static_configs:
      - targets: ["replay-server:9151"]

  - job_name: learner
    scheme: https
    authorization:
      credentials_file: /tmp/td3fd-token
    tls_config:
      ca_file: /data/tls/ca.crt
      cert_file: /data/tls/tls.crt
      key_file: /data/tls/tls.key
    static_configs:
      - targets: ["learner:9152"]

  - job_name: actor
    scheme: http
    dns_sd_configs:
      - names: ["actor", "actor-shm"]
        type: A
        port: 9153
        refresh_interval: 10s
