# Scale on CPU: preprocessing (alignment) and ONNX inference are CPU-bound, so CPU tracks load.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: speechmesh
  labels:
    app.kubernetes.io/name: speechmesh
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: speechmesh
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
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300  # a new pod costs a model load and warm-up; do not flap
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
