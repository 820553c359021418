# speechmesh replicas: stateless, so the HorizontalPodAutoscaler (hpa.yaml) adds and removes pods freely.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: speechmesh
  labels:
    app.kubernetes.io/name: speechmesh
    app.kubernetes.io/component: animator
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: speechmesh
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0  # a new pod is ready (model loaded, warmed up) before an old one goes
  template:
    metadata:
      labels:
        app.kubernetes.io/name: speechmesh
        app.kubernetes.io/component: animator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Above SPEECHMESH_GRACEFUL_SHUTDOWN_SECONDS plus the preStop pause: in-flight requests finish.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: speechmesh
          image: speechmesh:0.1.0  # kustomization.yaml sets the registry and tag
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          envFrom:
            - configMapRef:
                name: speechmesh-config
          env:
            # One preprocessing worker per CPU of the limit: os.cpu_count() in a pod sees the node's cores.
            - name: SPEECHMESH_WORKERS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: SPEECHMESH_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: speechmesh-api-keys
                  key: keys
                  optional: true  # no secret: no keys (every route open)
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          # Startup: loading the model and the warm-up request take 10-60 s on a loaded CPU.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 36
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # Endpoints stop sending new requests before the server starts its graceful shutdown.
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: cache
              mountPath: /var/cache/speechmesh
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 1Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
