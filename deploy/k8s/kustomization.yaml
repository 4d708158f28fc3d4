# kubectl apply -k deploy/k8s   (the image: `kustomize edit set image calidet=REGISTRY/calidet:TAG`)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: calidet
resources:
  - configmap.yaml
  - secret.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: calidet
    newTag: 0.1.0
