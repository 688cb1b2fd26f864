apiVersion: v1
kind: Namespace
metadata:
  name: rewind
  labels:
    app.kubernetes.io/part-of: rewind
