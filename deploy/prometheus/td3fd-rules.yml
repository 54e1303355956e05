# Recording rules for the td3fd cluster (deploy/prometheus/prometheus.yml loads them).
groups:
  - name: td3fd
    rules:
      # Transitions the replay server stored per second (actors' and demonstrations').
      - record: td3fd:replay_inserts:rate1m
        expr: rate(td3fd_replay_inserts_total[1m])
      # Mini-batches the learner sampled per second.
      - record: td3fd:replay_samples:rate1m
        expr: rate(td3fd_replay_samples_total[1m])
      # Learner updates per second.
      - record: td3fd:learner_updates:rate1m
        expr: rate(td3fd_learner_update_step[1m])
      # Env steps per second, per actor and in all.
      - record: td3fd:actor_env_steps:rate1m
        expr: rate(td3fd_actor_env_steps_total[1m])
      - record: td3fd:env_steps:rate1m
        expr: sum(rate(td3fd_actor_env_steps_total[1m]))
      # How many policy versions each actor is behind the learner's latest.
      - record: td3fd:actor_policy_version_lag
        expr: scalar(max(td3fd_learner_policy_version)) - td3fd_actor_policy_version
