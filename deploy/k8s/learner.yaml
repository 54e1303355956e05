apiVersion: v1
kind: Service
metadata:
  name: learner
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: td3fd}
spec:
  selector: {app.kubernetes.io/name: learner}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
    - {name: metrics, port: 9152, targetPort: metrics}
---
apiVersion: v1
kind: Service
metadata:
  name: learner-headless
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: td3fd}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: learner}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: td3fd}
spec:
  serviceName: learner-headless
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: td3fd}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9152"}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      # A checkpoint is written on SIGTERM.
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: td3fd
          args: ["learner", "--replay=https://replay-server:50051", "--run-dir=/data/learner", "--config=/etc/td3fd/td3fd.toml"]
          env:
            - name: TD3FD_LEARNER_SET
              valueFrom: {configMapKeyRef: {name: td3fd-config, key: TD3FD_LEARNER_SET}}
            - name: TD3FD_TOKEN
              valueFrom: {secretKeyRef: {name: td3fd-token, key: token}}
            # mTLS between all pods, each role with its own certificate (the td3fd-tls-learner Secret: kustomization.yaml).
            - {name: TD3FD_TLS_CERT, value: /etc/td3fd-tls/tls.crt}
            - {name: TD3FD_TLS_KEY, value: /etc/td3fd-tls/tls.key}
            - {name: TD3FD_TLS_CLIENT_CA, value: /etc/td3fd-tls/ca.crt}
            - {name: TD3FD_TLS_CA, value: /etc/td3fd-tls/ca.crt}
            - {name: TD3FD_TLS_CLIENT_CERT, value: /etc/td3fd-tls/tls.crt}
            - {name: TD3FD_TLS_CLIENT_KEY, value: /etc/td3fd-tls/tls.key}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9152}
          # Exec probes: the kubelet's gRPC probe speaks no TLS.
          readinessProbe:
            exec: {command: ["td3fd-health", "https://127.0.0.1:50052", "--service", "td3fd.v1.LearnerService"]}
            periodSeconds: 5
          livenessProbe:
            exec: {command: ["td3fd-health", "https://127.0.0.1:50052", "--service", "td3fd.v1.LearnerService"]}
            initialDelaySeconds: 60
            periodSeconds: 10
            failureThreshold: 6
          volumeMounts:
            - {name: data, mountPath: /data/learner}
            - {name: config, mountPath: /etc/td3fd, readOnly: true}
            - {name: tls, mountPath: /etc/td3fd-tls, readOnly: true}
          resources:
            # an update runs on `threads` (td3fd.toml [learner]; 0: one per core) CPU threads; for CUDA set
            # device = "cuda" there and add a GPU limit (nvidia.com/gpu: 1) here.
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 6Gi}
      volumes:
        - name: config
          configMap:
            name: td3fd-config
            items: [{key: td3fd.toml, path: td3fd.toml}]
        - name: tls
          secret: {secretName: td3fd-tls-learner, defaultMode: 0400}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 2Gi}
