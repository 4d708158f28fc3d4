# Every CALIDET_* setting of service/settings.py that is not a secret (tests/test_deploy.py checks the
# names, and that Settings accepts the values). The admin token and the store URL are in secret.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: calidet-config
  labels:
    app.kubernetes.io/name: calidet
data:
  # the bundle baked into the image; the state dir is the pod's volume (deployment.yaml)
  CALIDET_BUNDLE: /app/models/default
  CALIDET_STATE_DIR: /var/lib/calidet
  # 2 workers x 1 onnxruntime thread on the 2 CPUs the pod requests: set the threads, since in a pod
  # os.cpu_count() is the node's cores, not the pod's share
  CALIDET_WORKERS: "2"
  CALIDET_THREADS: "1"
  # onnxruntime's threads block between runs instead of busy-waiting (BENCHMARKS.md)
  CALIDET_ONNX_SPINNING: "run"
  # onnxruntime execution providers, best first (cuda,cpu needs an image with the gpu extra and a GPU)
  CALIDET_PROVIDERS: cpu
  CALIDET_MAX_BODY_MB: "64"
  CALIDET_MAX_POINTS: "400000"
  CALIDET_MAX_FRAMES: "8"
  CALIDET_MAX_RECAL_FRAMES: "400"
  CALIDET_MAX_CONCURRENCY: "2"
  CALIDET_MAX_QUEUE: "16"
  CALIDET_RELOAD_INTERVAL_S: "0.25"
  CALIDET_DEFAULT_SCORE_THRESHOLD: "0.1"
  CALIDET_BODY_TIMEOUT_S: "30"
  CALIDET_BODY_MIN_RATE_KBPS: "64"
  CALIDET_HEADER_TIMEOUT_S: "10"
  CALIDET_HTTP_PARSER: "httptools"
  CALIDET_KEEP_ALIVE_S: "5"
  CALIDET_MAX_HEADER_KB: "16"
  CALIDET_MAX_LABELS_MB: "4"
  # below terminationGracePeriodSeconds (deployment.yaml) less the preStop pause
  CALIDET_GRACEFUL_SHUTDOWN_S: "30"
