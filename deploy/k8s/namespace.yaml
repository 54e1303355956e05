apiVersion: v1
kind: Namespace
metadata:
  name: td3fd
  labels:
    app.kubernetes.io/part-of: td3fd
