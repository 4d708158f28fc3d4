# The service: 2 replicas (the HPA adds more) sharing the PostgreSQL calibrator store of the Secret's
# CALIDET_STORE_URL. Each pod runs `calidet serve` (2 uvicorn workers) as uid 10001 with a read-only root;
# /tmp (the Prometheus multiprocess files, request bodies spooled by multipart) and the state dir are
# emptyDirs. Rolling updates add a pod before one goes, and a pod takes traffic once /readyz says so.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: calidet
  labels:
    app.kubernetes.io/name: calidet
spec:
  replicas: 2
  revisionHistoryLimit: 10  # `kubectl rollout undo` goes back through these
  selector:
    matchLabels:
      app.kubernetes.io/name: calidet
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: calidet
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: calidet
      containers:
        - name: calidet
          image: calidet
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: calidet-config
          env:
            - name: CALIDET_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: calidet-secrets
                  key: CALIDET_ADMIN_TOKEN
            - name: CALIDET_STORE_URL
              valueFrom:
                secretKeyRef:
                  name: calidet-secrets
                  key: CALIDET_STORE_URL
            # matplotlib's cache, off the read-only home directory
            - name: MPLCONFIGDIR
              value: /tmp/matplotlib
            # numba's compiled kernels (the BEV pass, NMS), cached for the container's restarts
            - name: NUMBA_CACHE_DIR
              value: /tmp/numba
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 1536Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          # the bundle and the calibrators load before uvicorn accepts connections: up to 60 s
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:  # let the endpoints drop this pod before uvicorn stops accepting
              exec:
                command: ["sleep", "5"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: state
              mountPath: /var/lib/calidet
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        - name: state
          emptyDir:
            sizeLimit: 256Mi
