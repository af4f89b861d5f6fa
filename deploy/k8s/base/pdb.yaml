# Voluntary disruptions (node drains, cluster upgrades) take one replica at a time; the HPA keeps
# at least two. Pods that are not ready yet (stuck in warm-up) may still be evicted, so a drain
# never waits on a pod that would not serve anyway.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: bi3d-serve
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
