# The td3fd cluster on one Docker host.
#
#   deploy/build.sh                      # images (no registry needed) and .env with the token
#   cd deploy && docker compose up -d    # or docker-compose up -d; two actors
#   docker compose up -d --scale actor=4
#   docker cp "$(docker compose ps -aq certs)":/data/tls/operator ./tls   # a client certificate for the host
#   set -a && . ./.env && set +a && TD3FD_TLS_CA=tls/ca.crt TD3FD_TLS_CLIENT_CERT=tls/tls.crt \
#     TD3FD_TLS_CLIENT_KEY=tls/tls.key td3fd status --learner https://127.0.0.1:50052 --replay https://127.0.0.1:50051
#   docker compose --profile iceoryx2 up -d --scale actor-shm=2   # actors on shared memory
#   docker compose --profile monitoring up -d   # Prometheus on 127.0.0.1:9090, scraping everything
#   docker compose down --volumes        # stop and forget demonstrations, replay, checkpoints
#
# Configuration: deploy/td3fd.toml (or the file TD3FD_CONFIG_FILE names), the same file
# `td3fd train` and Kubernetes use, mounted into every service at /etc/td3fd/td3fd.toml
# (TD3FD_CONFIG); each service reads its own section. Environment (or deploy/.env): TD3FD_TOKEN
# (required; build.sh writes one), TD3FD_IMAGE_TAG, TD3FD_WORLD and TD3FD_DEMO_EPISODES (the
# demonstrations; keep the world equal to the file's [actor] world), TD3FD_LEARNER_SET (learner
# keys over the file's), TD3FD_LEARNER_PORT / TD3FD_REPLAY_PORT / TD3FD_PROMETHEUS_PORT (host
# ports, on 127.0.0.1 only).
#
# Security: every gRPC listener speaks mTLS and requires the token. The one-shot `certs` service
# makes a local CA and one certificate per role (`td3fd certs`) on first start, each into a volume
# of its own: tls-ca (the CA's key; mounted by certs alone), tls-replay-server and tls-learner
# (server and client, valid for their service names, localhost and 127.0.0.1), tls-actor (client
# only: an actor's key cannot serve as the replay server or the learner) and tls-operator (client
# only: Prometheus, and the host's status and grpcurl). Each service mounts its own at /data/tls.
# Reflection and the services' /metrics need the token and a client certificate too
# (TD3FD_OPEN_METRICS=true opens them to a Prometheus without). An actor, holding no server
# identity, serves its /metrics (counters, on the compose network only) in plain HTTP without
# the token. To use your own CA, put ca.crt, tls.crt and tls.key of each role in its volume.

# A client's environment (the actors): the token, the file, and its own certificate.
x-client-env: &client-env
  TD3FD_TOKEN: ${TD3FD_TOKEN:?TD3FD_TOKEN is not set; deploy/build.sh writes one into deploy/.env}
  TD3FD_CONFIG: /etc/td3fd/td3fd.toml
  TD3FD_TLS_CA: /data/tls/ca.crt
  TD3FD_TLS_CLIENT_CERT: /data/tls/tls.crt
  TD3FD_TLS_CLIENT_KEY: /data/tls/tls.key

# A server's (the replay server, the learner): the same certificate on its listeners, and mTLS.
x-server-env: &server-env
  <<: *client-env
  TD3FD_TLS_CERT: /data/tls/tls.crt
  TD3FD_TLS_KEY: /data/tls/tls.key
  TD3FD_TLS_CLIENT_CA: /data/tls/ca.crt
  TD3FD_OPEN_METRICS: ${TD3FD_OPEN_METRICS:-false}

x-config: &config
  type: bind
  source: ${TD3FD_CONFIG_FILE:-./td3fd.toml}
  target: /etc/td3fd/td3fd.toml
  read_only: true

x-actor: &actor
  image: td3fd:${TD3FD_IMAGE_TAG:-latest}
  command: ["actor"]
  depends_on:
    learner:
      condition: service_healthy
  restart: unless-stopped
  # Unacknowledged transitions are flushed on SIGTERM (at most 30 s).
  stop_grace_period: 45s

services:
  # One-shot: a local CA and every role's certificate, each in its volume, unless they are there.
  certs:
    image: td3fd:${TD3FD_IMAGE_TAG:-latest}
    command: ["certs", "--if-missing", "--out=/data/tls"]
    volumes:
      - tls-ca:/data/tls/ca
      - tls-replay-server:/data/tls/replay-server
      - tls-learner:/data/tls/learner
      - tls-actor:/data/tls/actor
      - tls-operator:/data/tls/operator
    restart: "no"

  # One-shot: records the expert's demonstrations into the demos volume unless they are there.
  demos:
    image: td3fd:${TD3FD_IMAGE_TAG:-latest}
    command:
      - record-demos
      - --if-missing
      - --world=${TD3FD_WORLD:-world1}
      - --episodes=${TD3FD_DEMO_EPISODES:-10}
      - --out=/data/demos/demos.safetensors
    volumes:
      - demos:/data/demos
    restart: "no"

  replay-server:
    image: td3fd-replay-server:${TD3FD_IMAGE_TAG:-latest}
    command:
      - --demos=/data/demos/demos.safetensors
      - --snapshot=/data/replay/replay.snapshot
      - --iceoryx2
    environment:
      <<: *server-env
    volumes:
      - *config
      - tls-replay-server:/data/tls:ro
      - demos:/data/demos:ro
      - replay:/data/replay
      # iceoryx2 intake for actor-shm containers: both folders shared, same UID on both sides.
      - iceoryx2-shm:/dev/shm
      - iceoryx2-tmp:/tmp/iceoryx2
    ports:
      - 127.0.0.1:${TD3FD_REPLAY_PORT:-50051}:50051
      - 127.0.0.1:${TD3FD_REPLAY_METRICS_PORT:-9151}:9151
    depends_on:
      certs:
        condition: service_completed_successfully
      demos:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "td3fd-health", "https://127.0.0.1:50051", "--service", "td3fd.v1.ReplayService"]
      interval: 5s
      timeout: 5s
      retries: 6
      start_period: 120s
    restart: unless-stopped
    # The snapshot is written on SIGTERM (a full 50 000-transition buffer is ~0.4 GB).
    stop_grace_period: 120s

  learner:
    image: td3fd:${TD3FD_IMAGE_TAG:-latest}
    command:
      - learner
      - --replay=https://replay-server:50051
      - --run-dir=/data/learner
    environment:
      <<: *server-env
      # Learner keys over the file's [learner]: "key=value key=value" (empty: none).
      TD3FD_LEARNER_SET: ${TD3FD_LEARNER_SET:-}
    volumes:
      - *config
      - tls-learner:/data/tls:ro
      - checkpoints:/data/learner/checkpoints
      - tensorboard:/data/learner/tensorboard
      - policies:/data/learner/policies
    ports:
      - 127.0.0.1:${TD3FD_LEARNER_PORT:-50052}:50052
      - 127.0.0.1:${TD3FD_LEARNER_METRICS_PORT:-9152}:9152
    depends_on:
      replay-server:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "td3fd-health", "https://127.0.0.1:50052", "--service", "td3fd.v1.LearnerService"]
      interval: 5s
      timeout: 5s
      retries: 6
      start_period: 60s
    restart: unless-stopped
    # A checkpoint is written on SIGTERM.
    stop_grace_period: 60s

  # Actors over gRPC: `--scale actor=N`. Each container's host name (its ID) is its identity, and
  # its episode and noise seeds derive from it.
  actor:
    <<: *actor
    scale: 2
    environment:
      <<: *client-env
      TD3FD_REPLAY_URL: https://replay-server:50051
      TD3FD_LEARNER_URL: https://learner:50052
      TD3FD_OPEN_METRICS: "true"
    volumes:
      - *config
      - tls-actor:/data/tls:ro

  # Actors on the replay server's host that insert over iceoryx2 shared memory (profile iceoryx2).
  actor-shm:
    <<: *actor
    profiles: ["iceoryx2"]
    environment:
      <<: *client-env
      TD3FD_TRANSPORT: iceoryx2
      TD3FD_LEARNER_URL: https://learner:50052
      TD3FD_OPEN_METRICS: "true"
    volumes:
      - *config
      - tls-actor:/data/tls:ro
      - iceoryx2-shm:/dev/shm
      - iceoryx2-tmp:/tmp/iceoryx2

  # Prometheus (profile monitoring): scrapes the replay server and the learner over mTLS with the
  # token (the operator's certificate) and every actor (found by DNS, whatever --scale made);
  # configuration and recording rules in deploy/prometheus/. http://127.0.0.1:${TD3FD_PROMETHEUS_PORT:-9090}
  prometheus:
    image: td3fd-prometheus:${TD3FD_IMAGE_TAG:-latest}
    profiles: ["monitoring"]
    environment:
      TD3FD_TOKEN: ${TD3FD_TOKEN:?TD3FD_TOKEN is not set; deploy/build.sh writes one into deploy/.env}
    volumes:
      - tls-operator:/data/tls:ro
      - type: bind
        source: ./prometheus
        target: /etc/prometheus
        read_only: true
      - prometheus:/prometheus
    ports:
      - 127.0.0.1:${TD3FD_PROMETHEUS_PORT:-9090}:9090
    depends_on:
      certs:
        condition: service_completed_successfully
    restart: unless-stopped

volumes:
  tls-ca:
  tls-replay-server:
  tls-learner:
  tls-actor:
  tls-operator:
  demos:
  replay:
  checkpoints:
  tensorboard:
  policies:
  prometheus:
  iceoryx2-shm:
    driver_opts: {type: tmpfs, device: tmpfs, o: "mode=1777"}
  iceoryx2-tmp:
    driver_opts: {type: tmpfs, device: tmpfs, o: "mode=1777"}
