# The coordinator: one replica (it is the only database writer), its SQLite database on a
# persistent volume (or Postgres from the Secret's `db-url`), gRPC and metrics behind a Service.
apiVersion: v1
kind: Service
metadata:
  name: dexopt-coordinator
  namespace: dexopt
  labels:
    app.kubernetes.io/name: dexopt
    app.kubernetes.io/component: coordinator
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "9090"
    prometheus.io/path: /metrics
spec:
  selector:
    app.kubernetes.io/name: dexopt
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dexopt-coordinator
  namespace: dexopt
  labels:
    app.kubernetes.io/name: dexopt
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1
  serviceName: dexopt-coordinator
  selector:
    matchLabels:
      app.kubernetes.io/name: dexopt
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dexopt
        app.kubernetes.io/component: coordinator
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 10
      containers:
        - name: coordinator
          image: dexopt
          args:
            - coordinator
            - --listen=0.0.0.0:50051
            - --metrics-listen=0.0.0.0:9090
            - --token-file=/secrets/token
            - --stay
          env:
            - name: DEXOPT_DB
              valueFrom:
                secretKeyRef:
                  name: dexopt-token
                  key: db-url
                  optional: true
            - name: DEXOPT_RUN
              value: study
            - name: DEXOPT_ANATOMIES
              value: synthetic-0,synthetic-1,synthetic-2,synthetic-3,synthetic-4
            - name: DEXOPT_ITERATIONS
              value: "4000"
            - name: DEXOPT_INITIAL_BUDGET
              value: "100000"
            - name: DEXOPT_BUDGET_STEP
              value: "1000"
            - name: DEXOPT_SEED
              value: "1"
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 6
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: data
              mountPath: /data
            - name: token
              mountPath: /secrets
              readOnly: true
      volumes:
        - name: token
          secret:
            secretName: dexopt-token
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
