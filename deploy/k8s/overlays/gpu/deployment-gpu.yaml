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
      # GPU nodes only, and tolerate the taint that keeps other workloads off them. Clusters whose
      # container runtime needs it (e.g. containerd without the NVIDIA runtime as default) also set
      # runtimeClassName: nvidia here.
      nodeSelector:
        nvidia.com/gpu.present: "true"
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
              memory: 12Gi
              nvidia.com/gpu: 1
      volumes:
        # Room for the CUDA JIT cache (CUDA_CACHE_PATH) besides scratch files.
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
