# Every setting is a SPEECHMESH_* variable (service/speechmesh/server/settings.py); the image sets HOST and the ports.
apiVersion: v1
kind: ConfigMap
metadata:
  name: speechmesh-config
  labels:
    app.kubernetes.io/name: speechmesh
data:
  SPEECHMESH_BACKEND: model
  SPEECHMESH_ENGINE: onnx
  SPEECHMESH_QUEUE_LENGTH: "64"
  SPEECHMESH_REQUEST_TIMEOUT: "60"
  SPEECHMESH_MAX_BATCH_SIZE: "8"
  SPEECHMESH_GRACEFUL_SHUTDOWN_SECONDS: "30"
