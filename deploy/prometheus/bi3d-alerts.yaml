# Prometheus alerting rules for bi3d-serve (a plain rules file: `promtool check rules` checks it and
# `promtool test rules bi3d-alerts.test.yaml` runs its unit tests).
#
# Load it with `rule_files:` in prometheus.yml, or, with the Prometheus Operator, wrap the `groups:`
# list in a PrometheusRule:
#
#   apiVersion: monitoring.coreos.com/v1
#   kind: PrometheusRule
#   metadata: {name: bi3d-serve, namespace: bi3d, labels: {release: prometheus}}
#   spec:
#     groups: <the groups below, unchanged>
#
# Alerts aggregate by (namespace, job): one alert per deployment, not per pod (outside Kubernetes
# namespace is just empty). Thresholds are starting points for the shipped model; tune the latency
# SLO to the hardware (bi3d-bench measures it).
groups:
  - name: bi3d-serve
    rules:
      # Server-side failures as a share of all requests. Client mistakes (bad_request, too_large) are
      # not the service's fault and stay out; overloaded (429), timeout, cancelled, unavailable and
      # internal count. The traffic floor keeps a handful of requests from paging anyone.
      #
      # bi3d_requests_total counts answered requests only and bi3d_request_failures_total the
      # failed ones, so all requests = answered + failed. Each series exists only once it has been
      # incremented: `X or Y * 0` stands in a zero for a missing side, so a deployment where every
      # request fails (no bi3d_requests_total at all) still alerts.
      - alert: Bi3dHighErrorRate
        expr: |
          (
              sum by (namespace, job) (rate(bi3d_request_failures_total{reason!~"bad_request|too_large|budget_too_small"}[5m]))
            /
              (
                  (sum by (namespace, job) (rate(bi3d_request_failures_total[5m])) or sum by (namespace, job) (rate(bi3d_requests_total[5m])) * 0)
                +
                  (sum by (namespace, job) (rate(bi3d_requests_total[5m])) or sum by (namespace, job) (rate(bi3d_request_failures_total[5m])) * 0)
              )
          ) > 0.05
          and
          (
              (sum by (namespace, job) (rate(bi3d_request_failures_total[5m])) or sum by (namespace, job) (rate(bi3d_requests_total[5m])) * 0)
            +
              (sum by (namespace, job) (rate(bi3d_requests_total[5m])) or sum by (namespace, job) (rate(bi3d_request_failures_total[5m])) * 0)
          ) > 0.1
        for: 10m
        labels:
          severity: critical
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $value | humanizePercentage }} of requests fail"
          description: >-
            More than 5% of requests failed for reasons other than bad input (bad_request,
            too_large) or a latency budget too small to fit (see Bi3dBudgetsDoNotFit) for 10 minutes. Break it down by reason:
            sum by (reason) (rate(bi3d_request_failures_total[5m])). overloaded means the pods shed
            load (see Bi3dLoadShedding); unavailable or internal point at the model or the GPU.

      # Latency SLO: p99 of binary-mode requests (one plane, the cheapest mode) over 1 s.
      - alert: Bi3dLatencySLOBreach
        expr: |
          histogram_quantile(0.99,
            sum by (namespace, job, le) (rate(bi3d_request_duration_seconds_bucket{mode="binary"}[5m]))
          ) > 1
          and
          sum by (namespace, job) (rate(bi3d_request_duration_seconds_count{mode="binary"}[5m])) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: binary-mode p99 latency {{ $value | humanizeDuration }}"
          description: >-
            The 99th percentile of bi3d_request_duration_seconds for mode="binary" has been above
            the 1 s SLO for 10 minutes. Check queue waits (bi3d_queue_wait_seconds) against compute
            (bi3d_stage_compute_seconds): waits mean too few replicas, compute means slow hardware
            or a CPU fallback.

      # A pod that stays not ready: warm-up failing or hanging, or stuck draining. On a first
      # TensorRT start with an empty engine cache, warm-up itself can take longer than this.
      - alert: Bi3dNotReady
        expr: bi3d_ready == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }} {{ $labels.pod }} ({{ $labels.instance }}) not ready for 5 minutes"
          description: >-
            bi3d_ready has been 0 for 5 minutes: the model is not loaded or not warmed up, or the
            process is shutting down. Its logs say which; with TensorRT an empty engine cache makes
            the first warm-up take minutes.

      # Work piling up in a stage queue (featnet: images, segnet: planes, regnet: requests; the
      # queues hold BI3D_QUEUE_CAPACITY=1024 by default).
      - alert: Bi3dQueueBacklog
        expr: max by (namespace, job, stage) (bi3d_queue_depth) > 256
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $value }} items queued for {{ $labels.stage }}"
          description: >-
            A pod's {{ $labels.stage }} queue has held more than 256 items for 10 minutes: the pods
            cannot keep up. Check whether the HPA is at maxReplicas and whether batches are full
            (bi3d_batch_size).

      # Items waiting long before a stage picks them up, even where the queue is short.
      - alert: Bi3dQueueWaitHigh
        expr: |
          histogram_quantile(0.99,
            sum by (namespace, job, stage, le) (rate(bi3d_queue_wait_seconds_bucket[5m]))
          ) > 0.5
          and
          sum by (namespace, job, stage) (rate(bi3d_queue_wait_seconds_count[5m])) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $labels.stage }} queue wait p99 {{ $value | humanizeDuration }}"
          description: >-
            The 99th percentile wait in the {{ $labels.stage }} queue has been above 500 ms for 10
            minutes. Scale out, or add sessions for that stage (BI3D_SESSIONS_PER_STAGE).

      # The admission limit (BI3D_MAX_INFLIGHT) turns requests away with 429 / RESOURCE_EXHAUSTED
      # (share of all requests, answered + failed, as above).
      - alert: Bi3dLoadShedding
        expr: |
          sum by (namespace, job) (rate(bi3d_request_failures_total{reason="overloaded"}[5m]))
            /
          (
              sum by (namespace, job) (rate(bi3d_request_failures_total[5m]))
            +
              (sum by (namespace, job) (rate(bi3d_requests_total[5m])) or sum by (namespace, job) (rate(bi3d_request_failures_total[5m])) * 0)
          )
          > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $value | humanizePercentage }} of requests rejected as overloaded"
          description: >-
            More than 1% of requests have been rejected by admission control for 10 minutes. If
            the HPA is at maxReplicas, raise it (or the node pool); otherwise check that
            prometheus-adapter serves bi3d_inflight_requests.

      # Latency budgets: requests refused because not even their cheapest plan fits (budget_too_small).
      - alert: Bi3dBudgetsDoNotFit
        expr: |
          sum by (namespace, job) (rate(bi3d_budget_rejections_total[5m]))
            /
          (
              sum by (namespace, job) (rate(bi3d_budget_rejections_total[5m]))
            +
              sum by (namespace, job) (rate(bi3d_budget_requests_total[5m]))
          )
          > 0.1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $value | humanizePercentage }} of budgeted requests refused as budget_too_small"
          description: >-
            More than 10% of requests with budget_ms have been refused for 15 minutes: the work
            queued ahead or the hardware leaves too little for their budgets. Compare
            bi3d_inflight_requests with the HPA's target (more replicas shorten the queue) and the
            cost model on /v1/model with the clients' budgets.

      # Latency budgets overrun: the cost model predicts too little.
      - alert: Bi3dBudgetOverruns
        expr: |
          sum by (namespace, job) (rate(bi3d_budget_overruns_total[5m]))
            /
          sum by (namespace, job) (rate(bi3d_budget_requests_total[5m]))
          > 0.05
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $value | humanizePercentage }} of budgeted answers came later than their budget"
          description: >-
            More than 5% of answers to requests with budget_ms arrived after their budget for 15
            minutes: the cost model is optimistic (see bi3d_budget_error_seconds), for example
            because the node's CPU or GPU is shared with another workload.

      # Jobs dropped inside the batching pipeline (deadline passed while queued, client gone).
      - alert: Bi3dDroppedJobs
        expr: sum by (namespace, job, stage, reason) (rate(bi3d_dropped_jobs_total[5m])) > 0.1
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "bi3d-serve {{ $labels.namespace }}/{{ $labels.job }}: {{ $labels.stage }} drops jobs ({{ $labels.reason }})"
          description: >-
            The {{ $labels.stage }} stage has dropped more than 0.1 jobs/s (reason
            {{ $labels.reason }}) for 15 minutes: requests expire or are abandoned while queued.
