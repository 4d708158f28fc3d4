# What the Deployment expects in the Secret calidet-secrets (not in kustomization.yaml: apply -k never
# overwrites it). Create it with real values:
#   kubectl create secret generic calidet-secrets \
#     --from-literal=CALIDET_ADMIN_TOKEN="$(openssl rand -hex 32)" \
#     --from-literal=CALIDET_STORE_URL='postgresql://calidet:PASSWORD@postgres:5432/calidet'
# The store URL is what makes replicas agree: every pod serves the active calibration of that database
# (LISTEN/NOTIFY); without it each pod would keep its own file store in its own emptyDir.
apiVersion: v1
kind: Secret
metadata:
  name: calidet-secrets
  labels:
    app.kubernetes.io/name: calidet
type: Opaque
stringData:
  CALIDET_ADMIN_TOKEN: REPLACE-WITH-A-LONG-RANDOM-TOKEN
  CALIDET_STORE_URL: postgresql://calidet:REPLACE-PASSWORD@postgres:5432/calidet
