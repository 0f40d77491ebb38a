# rndf-server replicas (image: docker/server.Dockerfile). Timing, all consistent:
#   readiness: grpc.health.v1 every 2 s, one failure takes the pod out of the endpoints;
#   on SIGTERM the server answers NOT_SERVING for RNDF_DRAIN_NOTICE_S = 6 s while it still
#   serves (readiness period x failure threshold = 2 s, with room for the endpoint change to
#   reach clients and kube-proxy), then gives in-flight calls up to RNDF_GRACE_S = 10 s;
#   terminationGracePeriodSeconds 30 > 6 + 10, so the kubelet's SIGKILL never cuts a drain.
# No preStop hook: the drain notice is the server's own (a preStop sleep would only delay SIGTERM).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rndf-server
  labels:
    app.kubernetes.io/name: rndf-server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: rndf-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rndf-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: rndf-server
      containers:
        - name: rndf-server
          image: rndf-server:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          env:
            - name: RNDF_ADDRESS
              value: 0.0.0.0:50051
            - name: RNDF_METRICS_PORT
              value: "9464"
            - name: RNDF_METRICS_HOST
              value: 0.0.0.0
            # compute threads = the CPU limit
            - name: RNDF_TORCH_THREADS
              value: "2"
            - name: RNDF_DRAIN_NOTICE_S
              value: "6"
            - name: RNDF_GRACE_S
              value: "10"
            - name: RNDF_LOG_FORMAT
              value: json
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # model load and warm-up: up to 2 minutes before liveness and readiness take over
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            timeoutSeconds: 1
            failureThreshold: 1
            successThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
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
          emptyDir:
            sizeLimit: 64Mi
