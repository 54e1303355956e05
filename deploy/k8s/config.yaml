# What operators tune without rebuilding. td3fd.toml is the cluster's one configuration, the same
# file as deploy/td3fd.toml (a test keeps the two equal): every pod mounts it at /etc/td3fd and
# reads its own section (TD3FD_CONFIG). The other keys are environment for the demonstrations'
# init container and the learner's overrides.
apiVersion: v1
kind: ConfigMap
metadata:
  name: td3fd-config
  labels:
    app.kubernetes.io/part-of: td3fd
data:
  # The demonstrations (keep the world equal to td3fd.toml's [actor] world).
  TD3FD_WORLD: world1
  TD3FD_DEMO_EPISODES: "10"
  # Learner keys over td3fd.toml's [learner]: "key=value key=value".
  TD3FD_LEARNER_SET: ""
  td3fd.toml: |
    # The td3fd cluster's one configuration: `td3fd train --config deploy/td3fd.toml`, compose
    # (mounted at /etc/td3fd/td3fd.toml) and Kubernetes (the td3fd-config ConfigMap, a copy of this
    # file that a test keeps equal) hand the same file to every process, and each service reads its
    # own section. A process's flags and environment variables override its section; a key its
    # service does not have is an error. Every key is optional (its default is shown).

    [replay]
    # FIFO capacity in transitions (demonstrations included).
    buffer_size = 50000
    # Keep demonstrations in a region that is never evicted.
    pin_demos = false
    # The rate limiter (Reverb's): batches the learner may sample per inserted actor transition
    # (1 = one update per env step, Algorithm 1; 0 = off), the size sampling starts at, and the slack.
    # `td3fd train` sets samples_per_insert and min_size_to_sample from [learner] (gradient_steps,
    # batch_size) and refuses a file where they differ; set them to match when running the services
    # yourself.
    samples_per_insert = 1.0
    min_size_to_sample = 128
    error_buffer = 256.0
    # `wal`: an insert is acknowledged once it is in the write-ahead log (fsync); `snapshot`: only
    # periodic snapshots (acks can be lost with a crash).
    durability = "wal"
    # Seconds between snapshots (0: only on shutdown).
    snapshot_interval_s = 300
    # The sampler's seed.
    seed = 0
    # What one caller may hold (RESOURCE_EXHAUSTED past each, naming it; docs/operating.md, "Limits"): streams
    # open at once, per connection (further calls wait) and in all; HTTP/2 keepalive; connections
    # open at once and how long one may say nothing; a unary Sample's longest wait; sampling memory
    # in flight per SampleStream and in all.
    max_streams_per_connection = 64
    max_streams = 1024
    keepalive_interval_s = 30
    keepalive_timeout_s = 10
    max_connections = 1024
    idle_timeout_s = 300
    max_sample_wait_s = 60
    max_sample_stream_mib = 256
    max_sample_mib = 1024

    [learner]
    # td3fd (the paper), td3 (no demonstrations) or bc (behaviour cloning only). Every key of the
    # training configuration is in learner/src/config.rs; the paper's values are the defaults.
    algorithm = "td3fd"
    batch_size = 128
    imitation_updates = 5000
    bc_decay_steps = 5000
    total_timesteps = 50000
    # Updates per env step (the replay server's samples_per_insert).
    gradient_steps = 1.0
    # The world the evaluations during training fly in (the actors' world), every eval_interval env
    # steps, eval_episodes fixed-seed episodes each.
    world = "world1"
    eval_interval = 2500
    eval_episodes = 20
    seed = 0
    device = "cpu"
    # CPU threads per update (0: one per core).
    threads = 0

    [actor]
    # The world the actors fly in (the learner evaluates in [learner] world) and its seed.
    world = "world1"
    world_seed = 0
    # Environments stepped together in each actor process.
    envs = 4
    # σ of the Gaussian exploration noise on the policy's actions.
    action_noise_sigma = 0.1
    # Subtracted from the training reward of a crashing step (the paper: 0).
    crash_penalty = 0.0
    # Domain randomisation, all off (docs/simulator.md): depth_noise, depth_dropout, takeoff_offset,
    # takeoff_altitude_spread, goal_distance_spread; with world_seeds, obstacle_size_spread and
    # obstacle_thinning.
    # Transitions per insert batch.
    batch_transitions = 64
