# Voluntary disruptions (node drains, upgrades) leave at least one ready replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: speechmesh
  labels:
    app.kubernetes.io/name: speechmesh
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: speechmesh
