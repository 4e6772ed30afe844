# kubectl apply -k deploy/k8s/overlays/external-redis  (edit secret.yaml first, or create it:
#   kubectl create secret generic pop-redis --from-literal=url=rediss://:PASSWORD@HOST:6380/0)
# A single Redis endpoint (primary or proxy): the client is not Redis Cluster aware
# (docs/operations.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - secret.yaml
