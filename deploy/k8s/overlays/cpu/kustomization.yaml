# bi3d-serve on CPU nodes: image bi3d-serve:cpu (deploy/docker/Dockerfile.cpu).
#
#   kubectl create namespace bi3d      # once (see deploy/README.md for the pod-security label)
#   kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bi3d

resources:
  - ../../base

# The image tag is the deployment's variable: CI sets it with
#   kustomize edit set image bi3d-serve=REGISTRY/bi3d-serve:cpu-GITSHA
images:
  - name: bi3d-serve
    newName: bi3d-serve
    newTag: cpu

configMapGenerator:
  - name: bi3d-serve-config
    behavior: merge
    literals:
      - BI3D_EXECUTION_PROVIDER=cpu
      # ONNX Runtime would otherwise start one thread per core of the node: match the CPU limit.
      - BI3D_INTRA_THREADS=4

patches:
  - path: deployment-cpu.yaml
  - path: hpa-cpu.yaml
