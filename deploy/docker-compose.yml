# The td3fd cluster on one Docker host.
#
#   deploy/build.sh                      # images (no registry needed) and .env with the token
#   cd deploy && docker compose up -d    # or docker-compose up -d; two actors
#   docker compose up -d --scale actor=4
#   set -a && . ./.env && set +a && td3fd status      # from the host, on 127.0.0.1:50052
#   docker compose --profile iceoryx2 up -d --scale actor-shm=2   # actors on shared memory
#   docker compose down --volumes        # stop and forget demonstrations, replay, checkpoints
#
# Settings (environment or deploy/.env): TD3FD_TOKEN (required; build.sh writes one),
# TD3FD_IMAGE_TAG, TD3FD_WORLD, TD3FD_DEMO_EPISODES, TD3FD_SAMPLES_PER_INSERT (0 = limiter off),
# TD3FD_LEARNER_SET (learner config overrides, "key=value key=value"), TD3FD_ENVS (environments
# per actor), TD3FD_LEARNER_PORT / TD3FD_REPLAY_PORT (host ports, on 127.0.0.1 only).

x-token: &token
  TD3FD_TOKEN: ${TD3FD_TOKEN:?TD3FD_TOKEN is not set; deploy/build.sh writes one into deploy/.env}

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
      <<: *token
      TD3FD_SAMPLES_PER_INSERT: ${TD3FD_SAMPLES_PER_INSERT:-1}
    volumes:
      - demos:/data/demos:ro
      - replay:/data/replay
      # iceoryx2 intake for actor-shm containers: both folders shared, same UID on both sides.
      - iceoryx2-shm:/dev/shm
      - iceoryx2-tmp:/tmp/iceoryx2
    ports:
      - 127.0.0.1:${TD3FD_REPLAY_PORT:-50051}:50051
      - 127.0.0.1:${TD3FD_REPLAY_METRICS_PORT:-9151}:9151
    depends_on:
      demos:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "td3fd-health", "http://127.0.0.1:50051", "--service", "td3fd.v1.ReplayService"]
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
      - --replay=http://replay-server:50051
      - --run-dir=/data/learner
    environment:
      <<: *token
      # The evaluation during training flies in the actors' world; later keys win.
      TD3FD_LEARNER_SET: world=${TD3FD_WORLD:-world1} ${TD3FD_LEARNER_SET:-}
    volumes:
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
      test: ["CMD", "td3fd-health", "http://127.0.0.1:50052", "--service", "td3fd.v1.LearnerService"]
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
      <<: *token
      TD3FD_REPLAY_URL: http://replay-server:50051
      TD3FD_LEARNER_URL: http://learner:50052
      TD3FD_WORLD: ${TD3FD_WORLD:-world1}
      TD3FD_ENVS: ${TD3FD_ENVS:-4}

  # Actors on the replay server's host that insert over iceoryx2 shared memory (profile iceoryx2).
  actor-shm:
    <<: *actor
    profiles: ["iceoryx2"]
    environment:
      <<: *token
      TD3FD_TRANSPORT: iceoryx2
      TD3FD_LEARNER_URL: http://learner:50052
      TD3FD_WORLD: ${TD3FD_WORLD:-world1}
      TD3FD_ENVS: ${TD3FD_ENVS:-4}
    volumes:
      - iceoryx2-shm:/dev/shm
      - iceoryx2-tmp:/tmp/iceoryx2

volumes:
  demos:
  replay:
  checkpoints:
  tensorboard:
  policies:
  iceoryx2-shm:
    driver_opts: {type: tmpfs, device: tmpfs, o: "mode=1777"}
  iceoryx2-tmp:
    driver_opts: {type: tmpfs, device: tmpfs, o: "mode=1777"}
