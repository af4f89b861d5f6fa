# Unit tests for bi3d-alerts.yaml: promtool test rules deploy/prometheus/bi3d-alerts.test.yaml
# (deploy/check.sh runs them when promtool is on PATH). Series carry the labels the Prometheus
# Operator attaches (namespace, job, pod, instance).
rule_files:
  - bi3d-alerts.yaml

evaluation_interval: 1m

tests:
  # Per minute: 100 answered, 10 internal failures, 50 bad_request failures: 10 of 160 requests
  # (6.25%) failed on the server's side, so it fires after 10 minutes; bad_request does not count.
  - interval: 1m
    input_series:
      - series: 'bi3d_requests_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http"}'
        values: '0+100x30'
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",reason="internal"}'
        values: '0+10x30'
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",reason="bad_request"}'
        values: '0+50x30'
    alert_rule_test:
      - eval_time: 8m
        alertname: Bi3dHighErrorRate
        exp_alerts: []
      - eval_time: 20m
        alertname: Bi3dHighErrorRate
        exp_alerts:
          - exp_labels:
              severity: critical
              namespace: bi3d
              job: bi3d-serve
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: 6.25% of requests fail"
              description: >-
                More than 5% of requests failed for reasons other than bad input (bad_request,
                too_large) or a latency budget too small to fit (see Bi3dBudgetsDoNotFit) for 10 minutes. Break it down by reason:
                sum by (reason) (rate(bi3d_request_failures_total[5m])). overloaded means the pods shed
                load (see Bi3dLoadShedding); unavailable or internal point at the model or the GPU.
      - eval_time: 20m
        alertname: Bi3dLoadShedding
        exp_alerts: []

  # Every request fails (unavailable): bi3d_requests_total never appears, the alert fires anyway.
  - interval: 1m
    input_series:
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="grpc",reason="unavailable"}'
        values: '0+30x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: Bi3dHighErrorRate
        exp_alerts:
          - exp_labels:
              severity: critical
              namespace: bi3d
              job: bi3d-serve
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: 100% of requests fail"
              description: >-
                More than 5% of requests failed for reasons other than bad input (bad_request,
                too_large) or a latency budget too small to fit (see Bi3dBudgetsDoNotFit) for 10 minutes. Break it down by reason:
                sum by (reason) (rate(bi3d_request_failures_total[5m])). overloaded means the pods shed
                load (see Bi3dLoadShedding); unavailable or internal point at the model or the GPU.

  # Admission control rejects 5 of 105 requests/min (4.8%): load shedding, and a server error rate
  # under the 5% threshold.
  - interval: 1m
    input_series:
      - series: 'bi3d_requests_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized",transport="http"}'
        values: '0+100x30'
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized",transport="http",reason="overloaded"}'
        values: '0+5x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: Bi3dHighErrorRate
        exp_alerts: []
      - eval_time: 20m
        alertname: Bi3dLoadShedding
        exp_alerts:
          - exp_labels:
              severity: warning
              namespace: bi3d
              job: bi3d-serve
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: 4.762% of requests rejected as overloaded"
              description: >-
                More than 1% of requests have been rejected by admission control for 10 minutes. If
                the HPA is at maxReplicas, raise it (or the node pool); otherwise check that
                prometheus-adapter serves bi3d_inflight_requests.

  # Only client errors (bad_request, too_large): no error-rate alert.
  - interval: 1m
    input_series:
      - series: 'bi3d_requests_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="full",transport="grpc"}'
        values: '0+100x30'
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="full",transport="grpc",reason="too_large"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: Bi3dHighErrorRate
        exp_alerts: []

  # A pod that never turns ready fires after 5 minutes; a ready one does not.
  - interval: 1m
    input_series:
      - series: 'bi3d_ready{namespace="bi3d",job="bi3d-serve",pod="p1",instance="10.0.0.1:8000"}'
        values: '0x10'
      - series: 'bi3d_ready{namespace="bi3d",job="bi3d-serve",pod="p2",instance="10.0.0.2:8000"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 3m
        alertname: Bi3dNotReady
        exp_alerts: []
      - eval_time: 6m
        alertname: Bi3dNotReady
        exp_alerts:
          - exp_labels:
              severity: warning
              namespace: bi3d
              job: bi3d-serve
              pod: p1
              instance: "10.0.0.1:8000"
            exp_annotations:
              summary: "bi3d-serve bi3d p1 (10.0.0.1:8000) not ready for 5 minutes"
              description: >-
                bi3d_ready has been 0 for 5 minutes: the model is not loaded or not warmed up, or the
                process is shutting down. Its logs say which; with TensorRT an empty engine cache makes
                the first warm-up take minutes.

  # Binary-mode requests all take 2-4 s (bucket le=4.096): p99 above the 1 s SLO.
  - interval: 1m
    input_series:
      - series: 'bi3d_request_duration_seconds_bucket{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",le="1.024"}'
        values: '0x30'
      - series: 'bi3d_request_duration_seconds_bucket{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",le="2.048"}'
        values: '0x30'
      - series: 'bi3d_request_duration_seconds_bucket{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",le="4.096"}'
        values: '0+60x30'
      - series: 'bi3d_request_duration_seconds_bucket{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http",le="+Inf"}'
        values: '0+60x30'
      - series: 'bi3d_request_duration_seconds_count{namespace="bi3d",job="bi3d-serve",pod="p1",mode="binary",transport="http"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: Bi3dLatencySLOBreach
        exp_alerts:
          - exp_labels:
              severity: warning
              namespace: bi3d
              job: bi3d-serve
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: binary-mode p99 latency 4.076s"
              description: >-
                The 99th percentile of bi3d_request_duration_seconds for mode="binary" has been above
                the 1 s SLO for 10 minutes. Check queue waits (bi3d_queue_wait_seconds) against compute
                (bi3d_stage_compute_seconds): waits mean too few replicas, compute means slow hardware
                or a CPU fallback.

  # A segnet queue at 300 planes for 15 minutes.
  - interval: 1m
    input_series:
      - series: 'bi3d_queue_depth{namespace="bi3d",job="bi3d-serve",pod="p1",stage="segnet"}'
        values: '300x15'
      - series: 'bi3d_queue_depth{namespace="bi3d",job="bi3d-serve",pod="p1",stage="featnet"}'
        values: '3x15'
    alert_rule_test:
      - eval_time: 12m
        alertname: Bi3dQueueBacklog
        exp_alerts:
          - exp_labels:
              severity: warning
              namespace: bi3d
              job: bi3d-serve
              stage: segnet
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: 300 items queued for segnet"
              description: >-
                A pod's segnet queue has held more than 256 items for 10 minutes: the pods
                cannot keep up. Check whether the HPA is at maxReplicas and whether batches are full
                (bi3d_batch_size).

  # A quarter of budgeted requests refused as budget_too_small: a budget warning, no error-rate alert.
  - interval: 1m
    input_series:
      - series: 'bi3d_requests_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized",transport="http"}'
        values: '0+30x30'
      - series: 'bi3d_budget_requests_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized"}'
        values: '0+30x30'
      - series: 'bi3d_budget_rejections_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized"}'
        values: '0+10x30'
      - series: 'bi3d_request_failures_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized",transport="http",reason="budget_too_small"}'
        values: '0+10x30'
      - series: 'bi3d_budget_overruns_total{namespace="bi3d",job="bi3d-serve",pod="p1",mode="quantized"}'
        values: '0+0x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: Bi3dHighErrorRate
        exp_alerts: []
      - eval_time: 25m
        alertname: Bi3dBudgetOverruns
        exp_alerts: []
      - eval_time: 25m
        alertname: Bi3dBudgetsDoNotFit
        exp_alerts:
          - exp_labels:
              severity: warning
              namespace: bi3d
              job: bi3d-serve
            exp_annotations:
              summary: "bi3d-serve bi3d/bi3d-serve: 25% of budgeted requests refused as budget_too_small"
              description: >-
                More than 10% of requests with budget_ms have been refused for 15 minutes: the work
                queued ahead or the hardware leaves too little for their budgets. Compare
                bi3d_inflight_requests with the HPA's target (more replicas shorten the queue) and the
                cost model on /v1/model with the clients' budgets.
