# kubectl apply -k deploy/k8s/overlays/in-cluster-redis
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - ../../redis
  - secret.yaml
