apiVersion: v1
kind: Service
metadata:
  name: calidet
  labels:
    app.kubernetes.io/name: calidet
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: calidet
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
