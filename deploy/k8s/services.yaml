# REST on port 80 and gRPC on 50051. A ClusterIP Service balances connections, not requests: gRPC clients that keep
# one connection open stick to one pod, so the headless speechmesh-grpc-headless lets them balance per call
# (target dns:///speechmesh-grpc-headless:50051 with the round_robin policy), or put a gRPC-aware proxy in front.
apiVersion: v1
kind: Service
metadata:
  name: speechmesh-http
  labels:
    app.kubernetes.io/name: speechmesh
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: speechmesh
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
      appProtocol: http
---
apiVersion: v1
kind: Service
metadata:
  name: speechmesh-grpc
  labels:
    app.kubernetes.io/name: speechmesh
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: speechmesh
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
apiVersion: v1
kind: Service
metadata:
  name: speechmesh-grpc-headless
  labels:
    app.kubernetes.io/name: speechmesh
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: speechmesh
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
