apiVersion: apps/v1
kind: Deployment
metadata:
  name: safeguard
  labels:
    app.kubernetes.io/name: safeguard
    app.kubernetes.io/part-of: rewind
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: safeguard
  template:
    metadata:
      labels:
        app.kubernetes.io/name: safeguard
        app.kubernetes.io/part-of: rewind
      annotations:
        # Each replica exports its own counters and latency histograms.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 15
      containers:
        - name: safeguard
          image: rewind/services:dev
          args: ["python", "-m", "services.safeguard"]
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9102
          envFrom:
            - configMapRef:
                name: rewind-config
          env:
            - name: REWIND_SAFEGUARD_HOST
              value: 0.0.0.0
            - name: REWIND_SAFEGUARD_PORT
              value: "50052"
            - name: REWIND_SAFEGUARD_METRICS_PORT
              value: "9102"
            # Worker processes on the one port (SO_REUSEPORT; docs/scaling.md): up to one per core
            # of the CPU limit, sessions shared in Redis. Worker i serves /metrics on 9102 + i, and
            # the annotation above scrapes worker 0 only: scale by replicas first.
            - name: REWIND_SAFEGUARD_WORKERS
              value: "1"
            - name: REWIND_SAFEGUARD_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rewind-auth
                  key: token
            - name: REWIND_SAFEGUARD_INFERENCE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rewind-auth
                  key: token
            - name: REWIND_SAFEGUARD_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rewind-auth
                  key: token
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 12
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            timeoutSeconds: 2
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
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
# Headless, for the same reason as inference: robots use dns:///safeguard:50052 and balance per Step.
apiVersion: v1
kind: Service
metadata:
  name: safeguard
  labels:
    app.kubernetes.io/name: safeguard
    app.kubernetes.io/part-of: rewind
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: safeguard
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: grpc
