# The service without its Redis: apply an overlay (overlays/in-cluster-redis or
# overlays/external-redis), which provides the Secret pop-redis (key: url).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: pop
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
