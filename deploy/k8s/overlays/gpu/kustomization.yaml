# bi3d-serve on NVIDIA GPU nodes with the CUDA execution provider: image bi3d-serve:cuda
# (deploy/docker/Dockerfile.cuda). For TensorRT use overlays/gpu-tensorrt, which builds on this one.
#
# Needs the NVIDIA device plugin (or the GPU Operator) advertising nvidia.com/gpu and an NVIDIA
# driver for CUDA 13 (R580 or newer) on those nodes; no node labels. The image has kernels for
# compute capability 7.5, 8.0, 8.6, 8.9, 9.0 and 12.0 only (onnxruntime-gpu 1.31.1, no PTX): a
# cluster that also has V100 (7.0) or B200 (10.0) nodes adds the gpu-architecture component
# (overlays/gpu-gfd shows how).
#
#   kubectl create namespace bi3d      # once (see deploy/README.md for the pod-security label)
#   kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bi3d

resources:
  - ../../base

# The image tag is the deployment's variable: CI sets it with
#   kustomize edit set image bi3d-serve=REGISTRY/bi3d-serve:cuda-GITSHA
images:
  - name: bi3d-serve
    newName: bi3d-serve
    newTag: cuda

configMapGenerator:
  - name: bi3d-serve-config
    behavior: merge
    literals:
      - BI3D_EXECUTION_PROVIDER=cuda
      # The pod sees exactly one GPU (nvidia.com/gpu: 1), always as device 0.
      - BI3D_DEVICE_ID=0
      # CPU threads only run the few nodes ONNX Runtime keeps on the CPU; decode/encode of images
      # runs on the server's own threads.
      - BI3D_INTRA_THREADS=2
      # Keep the CUDA JIT cache on the writable /tmp volume (the root filesystem is read-only).
      - CUDA_CACHE_PATH=/tmp/cuda-cache
      # Stage tensors stay on the GPU between stages; only the answer is copied back (the
      # default with cuda/tensorrt, said here so the pod's config shows it).
      - BI3D_STAGE_IO=device
      # Sized for a 16 GB card (T4): ONNX Runtime's arena may take 12 GiB, and requests are
      # admitted while their stage tensors (features, matching cost, guide, logits: about 110 MiB
      # per megapixel of padded input) fit in 6 GiB, leaving the rest for the weights and one
      # batch's activations; over it a request gets 429, alone over it 413. Raise both with the
      # card (24 GB: 20480 / 12288).
      - BI3D_GPU_MEM_LIMIT_MB=12288
      - BI3D_DEVICE_MEMORY_BUDGET_MB=6144

patches:
  - path: deployment-gpu.yaml
  - path: hpa-gpu.yaml
