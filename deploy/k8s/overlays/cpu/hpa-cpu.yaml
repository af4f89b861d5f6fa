# A CPU pod saturates at far fewer concurrent requests than a GPU pod: with 4 cores, more than ~8
# requests in flight only lengthens the stage queues (bi3d_queue_wait_seconds). Scale on 8 per pod,
# and allow more, cheaper replicas.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: bi3d-serve
spec:
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric:
          name: bi3d_inflight_requests
        target:
          type: AverageValue
          averageValue: "8"
