# Scales on requests in flight per pod (HTTP requests + gRPC frames being processed), the
# bi3d_inflight_requests gauge summed over its transports and averaged over 2 minutes by
# prometheus-adapter (rule in deploy/k8s/prometheus-adapter-rules.yaml, served through the
# custom.metrics.k8s.io API under the same name). In-flight work is what the server's admission
# limit (BI3D_MAX_INFLIGHT=64) caps, so the target of 32 scales out well before pods answer 429.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: bi3d-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: bi3d-serve
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: bi3d_inflight_requests
        target:
          type: AverageValue
          averageValue: "32"
  behavior:
    # Up fast (a new pod needs its warm-up before it helps), down slowly (warm-up is expensive to
    # repeat, above all on GPUs).
    scaleUp:
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
        - type: Percent
          value: 50
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      selectPolicy: Min
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
