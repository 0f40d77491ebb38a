# Voluntary disruptions (node drains, upgrades) take one replica at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rndf-server
  labels:
    app.kubernetes.io/name: rndf-server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rndf-server
