apiVersion: apps/v1
kind: Deployment
metadata:
  name: inference
  labels:
    app.kubernetes.io/name: inference
    app.kubernetes.io/part-of: rewind
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: inference
  template:
    metadata:
      labels:
        app.kubernetes.io/name: inference
        app.kubernetes.io/part-of: rewind
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # Drain in-flight steps: the server reports NOT_SERVING, then stops with a grace period.
      terminationGracePeriodSeconds: 15
      containers:
        - name: inference
          image: rewind/inference:dev
          args: ["python", "-m", "services.inference"]
          ports:
            - name: grpc
              containerPort: 50051
          env:
            - name: REWIND_INFERENCE_HOST
              value: 0.0.0.0
            - name: REWIND_INFERENCE_PORT
              value: "50051"
            - name: REWIND_INFERENCE_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rewind-auth
                  key: token
            - name: REWIND_INFERENCE_DEVICE
              valueFrom:
                configMapKeyRef:
                  name: rewind-config
                  key: REWIND_INFERENCE_DEVICE
            - name: REWIND_INFERENCE_POLICIES
              valueFrom:
                configMapKeyRef:
                  name: rewind-config
                  key: REWIND_INFERENCE_POLICIES
          # Native gRPC probes against grpc.health.v1 (exempt from the bearer token).
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 24  # loading the model may take up to 2 min
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
---
# Headless: DNS returns every ready pod, so gRPC clients (dns:/// + round_robin) balance per call.
apiVersion: v1
kind: Service
metadata:
  name: inference
  labels:
    app.kubernetes.io/name: inference
    app.kubernetes.io/part-of: rewind
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: inference
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
