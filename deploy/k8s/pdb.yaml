# A node drain takes one pod at a time; the others keep serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: calidet
  labels:
    app.kubernetes.io/name: calidet
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: calidet
