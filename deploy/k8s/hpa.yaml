# Inference is CPU-bound: scale on CPU against the 2 CPUs each pod requests. Scaling down waits 5 minutes
# of low load, so that a burst does not make pods come and go.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: calidet
  labels:
    app.kubernetes.io/name: calidet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: calidet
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
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
