# bi3d-serve with the TensorRT execution provider: the gpu overlay plus image
# bi3d-serve:cuda-tensorrt (Dockerfile.cuda --target runtime-tensorrt), BI3D_EXECUTION_PROVIDER=
# tensorrt and a persistent engine cache.
#
# TensorRT compiles an engine per graph and input profile on first use, which takes minutes. The
# server writes engines and the timing cache to BI3D_TRT_CACHE_DIR; this overlay mounts a
# ReadWriteMany PersistentVolumeClaim there, shared by all replicas, so only the first pod after a
# model or image change pays for the build. A rolling update (maxSurge 1, maxUnavailable 0) starts
# one new pod at a time, so that first pod fills the cache before the others start.
#
# Engines depend on the GPU model, the TensorRT version and the model bundle: use one claim per GPU
# type, and empty it (or use a new claim) when the image's TensorRT or the model changes.
# Without an RWX storage class, replace the claim by an emptyDir in deployment-tensorrt.yaml: each
# pod then builds its engines at every start (the 15-minute startupProbe allows for that).
#
#   kubectl apply -k deploy/k8s/overlays/gpu-tensorrt
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bi3d

resources:
  - ../gpu
  - pvc-tensorrt-cache.yaml

images:
  - name: bi3d-serve
    newName: bi3d-serve
    newTag: cuda-tensorrt

configMapGenerator:
  - name: bi3d-serve-config
    behavior: merge
    literals:
      - BI3D_EXECUTION_PROVIDER=tensorrt
      - BI3D_TRT_CACHE_DIR=/var/cache/bi3d/tensorrt
      - BI3D_TRT_FP16=true

labels:
  - pairs:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
      app.kubernetes.io/component: inference
      app.kubernetes.io/part-of: bi3d-serve
      app.kubernetes.io/managed-by: kustomize
    includeSelectors: false
    includeTemplates: false

patches:
  - path: deployment-tensorrt.yaml
