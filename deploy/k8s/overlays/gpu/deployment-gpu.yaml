apiVersion: apps/v1
kind: Deployment
metadata:
  name: bi3d-serve
spec:
  strategy:
    rollingUpdate:
      # A surge pod needs a free GPU. On a cluster without spare GPUs set maxSurge: 0 and
      # maxUnavailable: 1 (the PodDisruptionBudget still limits voluntary evictions to one).
      maxUnavailable: 0
      maxSurge: 1
  template:
    spec:
      # The GPU request (limits nvidia.com/gpu below) is what places the pod: only nodes whose
      # device plugin advertises nvidia.com/gpu can take it, on any cluster. No node label is
      # required (nvidia.com/gpu.present is set by the GPU Operator only; a plain device-plugin
      # cluster has none). Tolerate the taint that usually keeps other workloads off GPU nodes.
      # Optional knobs, as kustomize components (deploy/k8s/components/, see overlays/gpu-gfd):
      # gpu-architecture (node affinity on GPU feature discovery labels: only GPUs the image has
      # kernels for) and runtime-class-nvidia (runtimeClassName: nvidia).
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: bi3d-server
          # CUDA start-up loads cuDNN/cuBLAS and runs the warm-up on the GPU: allow 60 x 10 s =
          # 10 minutes before the kubelet gives up (it is usually well under one).
          startupProbe:
            periodSeconds: 10
            failureThreshold: 60
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              # host memory: the budget defaults to 80 % of it from the cgroup (9.6 GiB); GPU
              # memory has its own (BI3D_GPU_MEM_LIMIT_MB, BI3D_DEVICE_MEMORY_BUDGET_MB)
              memory: 12Gi
              nvidia.com/gpu: 1
      volumes:
        # Room for the CUDA JIT cache (CUDA_CACHE_PATH) besides scratch files.
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
