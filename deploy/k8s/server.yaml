# The aggregation server: one replica (its state is a SQLite file on a ReadWriteOnce volume, so
# two servers must never run at once: strategy Recreate), TLS and vehicle tokens from the
# Secret fedvru-server-pki (kustomization.yaml), metrics scraped through the prometheus.io
# annotations. Settings are the same FEDVRU_* variables as in docker-compose.yml.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: fedvru-server-state
  labels:
    app.kubernetes.io/name: fedvru
    app.kubernetes.io/component: server
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fedvru-server
  labels:
    app.kubernetes.io/name: fedvru
    app.kubernetes.io/component: server
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: fedvru
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fedvru
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: server
          image: fedvru:dev
          imagePullPolicy: IfNotPresent
          args: ["server"]
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          env:
            - name: FEDVRU_TLS_CERT_FILE
              value: /var/lib/fedvru/pki/server.pem
            - name: FEDVRU_TLS_KEY_FILE
              value: /var/lib/fedvru/pki/server.key
            - name: FEDVRU_TOKENS_FILE
              value: /var/lib/fedvru/pki/vehicle-tokens
            - name: FEDVRU_NUM_ROUNDS
              value: "20"
            - name: FEDVRU_MIN_AVAILABLE_CLIENTS
              value: "3"
            - name: FEDVRU_MIN_FIT_CLIENTS
              value: "2"
            - name: FEDVRU_MIN_FIT_RESULTS
              value: "2"
            - name: FEDVRU_ROUND_TIMEOUT_S
              value: "30"
            - name: FEDVRU_EVAL_TIMEOUT_S
              value: "20"
            - name: FEDVRU_HEARTBEAT_INTERVAL_S
              value: "5"
            - name: FEDVRU_MAX_LONG_POLL_S
              value: "10"
          volumeMounts:
            - name: state
              mountPath: /var/lib/fedvru/state
            - name: pki
              mountPath: /var/lib/fedvru/pki
              readOnly: true
          # The built-in gRPC probe speaks no TLS; the image's probe asks grpc.health.v1 over TLS.
          startupProbe:
            exec:
              command: ["python", "/opt/fedvru/deploy/healthcheck.py"]
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 24
          readinessProbe:
            exec:
              command: ["python", "/opt/fedvru/deploy/healthcheck.py"]
            periodSeconds: 10
            timeoutSeconds: 5
          livenessProbe:
            exec:
              command: ["python", "/opt/fedvru/deploy/healthcheck.py"]
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              memory: 2Gi
      volumes:
        - name: state
          persistentVolumeClaim:
            claimName: fedvru-server-state
        - name: pki
          secret:
            secretName: fedvru-server-pki
            defaultMode: 0440
---
apiVersion: v1
kind: Service
metadata:
  name: fedvru-server
  labels:
    app.kubernetes.io/name: fedvru
    app.kubernetes.io/component: server
spec:
  selector:
    app.kubernetes.io/name: fedvru
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
