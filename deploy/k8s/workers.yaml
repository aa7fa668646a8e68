# Workers: stateless; `replicas` is the scaling knob (one per 128-core node). Each worker
# splits its threads between `--jobs` concurrent evaluations (about 16 threads each, where one
# evaluation's speed-up levels off: docs/DEPLOY.md "Sizing").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dexopt-worker
  namespace: dexopt
  labels:
    app.kubernetes.io/name: dexopt
    app.kubernetes.io/component: worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: dexopt
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dexopt
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: dexopt
                    app.kubernetes.io/component: worker
      containers:
        - name: worker
          image: dexopt
          args:
            - worker
            - --coordinator=http://dexopt-coordinator:50051
            - --token-file=/secrets/token
            - --threads=124
            - --jobs=8
            - --stay
            - --alive-file=/tmp/alive
          env:
            - name: RUST_LOG
              value: info
          readinessProbe:
            exec:
              command: ["dexopt", "health", "--file", "/tmp/alive", "--max-age-s", "30"]
            initialDelaySeconds: 5
            periodSeconds: 10
          livenessProbe:
            exec:
              command: ["dexopt", "health", "--file", "/tmp/alive", "--max-age-s", "120"]
            initialDelaySeconds: 30
            periodSeconds: 30
          resources:
            requests:
              cpu: "124"
              memory: 32Gi
            limits:
              cpu: "128"
              memory: 64Gi
          volumeMounts:
            - name: token
              mountPath: /secrets
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: token
          secret:
            secretName: dexopt-token
            items:
              - key: token
                path: token
        - name: tmp
          emptyDir: {}
