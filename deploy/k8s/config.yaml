# What operators tune without rebuilding: read by every pod as environment, and the learner's
# TOML (missing keys take the paper's values; see `learner/src/config.rs` for every key).
apiVersion: v1
kind: ConfigMap
metadata:
  name: td3fd-config
  labels:
    app.kubernetes.io/part-of: td3fd
data:
  TD3FD_WORLD: world1
  TD3FD_DEMO_EPISODES: "10"
  # Batches per inserted transition (1 = one update per env step; 0 = limiter off).
  TD3FD_SAMPLES_PER_INSERT: "1"
  # Environments stepped together in each actor pod.
  TD3FD_ENVS: "4"
  # Learner overrides on top of learner.toml: "key=value key=value".
  TD3FD_LEARNER_SET: ""
  learner.toml: |
    # TD3fD with the paper's hyper-parameters; change here, then restart the learner.
    algorithm = "td3fd"
    batch_size = 128
    device = "cpu"
