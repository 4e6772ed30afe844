# A single in-cluster Redis for the track cache (no persistence: tracks live seconds).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - statefulset.yaml
  - service.yaml
