apiVersion: apps/v1
kind: Deployment
metadata:
  name: admin
  labels:
    app.kubernetes.io/name: admin
    app.kubernetes.io/part-of: rewind
spec:
  # One writer for the artifact store (aliases move atomically within one process).
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: admin
  template:
    metadata:
      labels:
        app.kubernetes.io/name: admin
        app.kubernetes.io/part-of: rewind
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: admin
          image: rewind/services:dev
          args: ["python", "-m", "services.admin"]
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: REWIND_ADMIN_HOST
              value: 0.0.0.0
            - name: REWIND_ADMIN_PORT
              value: "8000"
            - name: REWIND_ADMIN_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rewind-auth
                  key: token
            - name: REWIND_ADMIN_DATA_DIR
              valueFrom:
                configMapKeyRef:
                  name: rewind-config
                  key: REWIND_ADMIN_DATA_DIR
            # The safeguard's Redis: the operator's view (live sessions, history, labels) reads it.
            - name: REWIND_ADMIN_STATE_URL
              valueFrom:
                configMapKeyRef:
                  name: rewind-config
                  key: REWIND_SAFEGUARD_STATE_URL
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: admin-data
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: admin-data
  labels:
    app.kubernetes.io/name: admin
    app.kubernetes.io/part-of: rewind
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
# HTTP: a normal ClusterIP (per-connection balancing is fine for one replica and short requests).
apiVersion: v1
kind: Service
metadata:
  name: admin
  labels:
    app.kubernetes.io/name: admin
    app.kubernetes.io/part-of: rewind
spec:
  selector:
    app.kubernetes.io/name: admin
  ports:
    - name: http
      port: 8000
      targetPort: http
