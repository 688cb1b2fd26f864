# Non-secret runtime settings shared by the services. The bearer token is NOT here: it lives in the
# Secret `rewind-auth` (key `token`), created out of band:
#   kubectl -n rewind create secret generic rewind-auth --from-literal=token="$(openssl rand -base64 32)"
apiVersion: v1
kind: ConfigMap
metadata:
  name: rewind-config
  labels:
    app.kubernetes.io/part-of: rewind
data:
  REWIND_SAFEGUARD_STATE_URL: redis://redis:6379/0
  # dns:/// + a headless Service: the gRPC client resolves every pod and balances per call
  # (round_robin, set by the client); a ClusterIP would pin each client to one pod.
  REWIND_SAFEGUARD_INFERENCE_TARGET: dns:///inference:50051
  REWIND_SAFEGUARD_ADMIN_URL: http://admin:8000
  REWIND_INFERENCE_DEVICE: cpu
  REWIND_INFERENCE_POLICIES: ""
  REWIND_ADMIN_DATA_DIR: /data
