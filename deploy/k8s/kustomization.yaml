# kubectl apply -k deploy/k8s   (the image: `kustomize edit set image calidet=REGISTRY/calidet:TAG`)
# The Secret calidet-secrets is not applied from here, so that an apply never overwrites the real one
# with placeholders: create it first (secret.example.yaml says how).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: calidet
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: calidet
    newTag: 0.1.0
