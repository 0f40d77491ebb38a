# 2 to 10 replicas by CPU (the compute threads keep a busy replica's CPU near its limit).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rndf-server
  labels:
    app.kubernetes.io/name: rndf-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: rndf-server
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
