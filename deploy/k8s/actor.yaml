# Actors: stateless, as many as the learner can use. Each pod's name is its identity (episode
# and noise seeds derive from it); transitions it has not had acknowledged are flushed on SIGTERM.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels: {app.kubernetes.io/name: actor, app.kubernetes.io/part-of: td3fd}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor, app.kubernetes.io/part-of: td3fd}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true}
      terminationGracePeriodSeconds: 45
      containers:
        - name: actor
          image: td3fd
          args: ["actor"]
          env:
            - name: TD3FD_REPLAY_URL
              value: https://replay-server:50051
            - name: TD3FD_LEARNER_URL
              value: https://learner:50052
            - name: TD3FD_CONFIG
              value: /etc/td3fd/td3fd.toml
            - name: TD3FD_TOKEN
              valueFrom: {secretKeyRef: {name: td3fd-token, key: token}}
            # mTLS between all pods, each role with its own certificate (the td3fd-tls-actor Secret: kustomization.yaml).
            - {name: TD3FD_TLS_CA, value: /etc/td3fd-tls/ca.crt}
            - {name: TD3FD_TLS_CLIENT_CERT, value: /etc/td3fd-tls/tls.crt}
            - {name: TD3FD_TLS_CLIENT_KEY, value: /etc/td3fd-tls/tls.key}
          volumeMounts:
            - {name: config, mountPath: /etc/td3fd, readOnly: true}
            - {name: tls, mountPath: /etc/td3fd-tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 1Gi}
      volumes:
        - name: config
          configMap:
            name: td3fd-config
            items: [{key: td3fd.toml, path: td3fd.toml}]
        - name: tls
          secret: {secretName: td3fd-tls-actor, defaultMode: 0400}
