# bi3d-serve: the parts every deployment shares. Apply an overlay (overlays/cpu, overlays/gpu,
# overlays/gpu-tensorrt), not this directory: the overlays pick the image, resources and provider.
#
#   kubectl kustomize deploy/k8s/overlays/gpu            # render
#   kubectl apply -k deploy/k8s/overlays/gpu             # apply
#
# Needs: metrics in Prometheus via the Prometheus Operator (servicemonitor.yaml) and
# prometheus-adapter serving the HPA's custom metric (deploy/k8s/prometheus-adapter-rules.yaml).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - networkpolicy.yaml
  - servicemonitor.yaml

# Server flags as BI3D_* environment variables (envFrom in the Deployment). The generated name gets
# a content hash, and kustomize rewrites the Deployment's reference, so a changed setting rolls the
# pods instead of waiting for their next restart. Overlays change values with `behavior: merge`.
configMapGenerator:
  - name: bi3d-serve-config
    envs:
      - server.env

# Selectors are written out in each manifest (the ServiceMonitor is a CRD that kustomize's label
# transformer does not know), so this only adds labels to metadata and the pod template.
labels:
  - pairs:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
      app.kubernetes.io/component: inference
      app.kubernetes.io/part-of: bi3d-serve
      app.kubernetes.io/managed-by: kustomize
    includeSelectors: false
    includeTemplates: true

# The image is set per overlay (images: newName/newTag); CI pins it with
#   cd deploy/k8s/overlays/gpu && kustomize edit set image bi3d-serve=REGISTRY/bi3d-serve:cuda-GITSHA
images:
  - name: bi3d-serve
    newTag: cpu
