# GPUs are few: cap the replicas at what the GPU node pool can hold.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: bi3d-serve
spec:
  minReplicas: 2
  maxReplicas: 8
