apiVersion: v1
kind: Service
metadata:
  name: replay-server
  labels: {app.kubernetes.io/name: replay-server, app.kubernetes.io/part-of: td3fd}
spec:
  selector: {app.kubernetes.io/name: replay-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9151, targetPort: metrics}
---
# Governing (headless) service of the StatefulSet.
apiVersion: v1
kind: Service
metadata:
  name: replay-server-headless
  labels: {app.kubernetes.io/name: replay-server, app.kubernetes.io/part-of: td3fd}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: replay-server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay-server
  labels: {app.kubernetes.io/name: replay-server, app.kubernetes.io/part-of: td3fd}
spec:
  serviceName: replay-server-headless
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: replay-server}
  template:
    metadata:
      labels: {app.kubernetes.io/name: replay-server, app.kubernetes.io/part-of: td3fd}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9151"}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      # A full buffer's snapshot is written on SIGTERM.
      terminationGracePeriodSeconds: 120
      initContainers:
        # Records the expert's demonstrations into the volume on first start only.
        - name: demos
          image: td3fd
          args: ["record-demos", "--if-missing", "--world=$(TD3FD_WORLD)", "--episodes=$(TD3FD_DEMO_EPISODES)", "--out=/data/store/demos.safetensors"]
          envFrom:
            - configMapRef: {name: td3fd-config}
          volumeMounts:
            - {name: data, mountPath: /data/store}
          resources:
            requests: {cpu: "1", memory: 512Mi}
      containers:
        - name: replay-server
          image: td3fd-replay-server
          args: ["--demos=/data/store/demos.safetensors", "--snapshot=/data/store/replay.snapshot"]
          env:
            - name: TD3FD_CONFIG
              value: /etc/td3fd/td3fd.toml
            - name: TD3FD_TOKEN
              valueFrom: {secretKeyRef: {name: td3fd-token, key: token}}
            # mTLS between all pods, each role with its own certificate (the td3fd-tls-replay-server Secret: kustomization.yaml).
            - {name: TD3FD_TLS_CERT, value: /etc/td3fd-tls/tls.crt}
            - {name: TD3FD_TLS_KEY, value: /etc/td3fd-tls/tls.key}
            - {name: TD3FD_TLS_CLIENT_CA, value: /etc/td3fd-tls/ca.crt}
            - {name: TD3FD_TLS_CA, value: /etc/td3fd-tls/ca.crt}
            - {name: TD3FD_TLS_CLIENT_CERT, value: /etc/td3fd-tls/tls.crt}
            - {name: TD3FD_TLS_CLIENT_KEY, value: /etc/td3fd-tls/tls.key}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9151}
          # Exec probes: the kubelet's gRPC probe speaks no TLS.
          readinessProbe:
            exec: {command: ["td3fd-health", "https://127.0.0.1:50051", "--service", "td3fd.v1.ReplayService"]}
            periodSeconds: 5
          livenessProbe:
            exec: {command: ["td3fd-health", "https://127.0.0.1:50051", "--service", "td3fd.v1.ReplayService"]}
            # Restoring a large snapshot takes a while.
            initialDelaySeconds: 120
            periodSeconds: 10
            failureThreshold: 6
          # One volume for both files (fsGroup makes it the td3fd user's).
          volumeMounts:
            - {name: data, mountPath: /data/store}
            - {name: config, mountPath: /etc/td3fd, readOnly: true}
            - {name: tls, mountPath: /etc/td3fd-tls, readOnly: true}
          resources:
            # 50 000 transitions of one 100 x 80 frame each, and the snapshot being written.
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
      volumes:
        - name: config
          configMap:
            name: td3fd-config
            items: [{key: td3fd.toml, path: td3fd.toml}]
        - name: tls
          secret: {secretName: td3fd-tls-replay-server, defaultMode: 0400}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 4Gi}
