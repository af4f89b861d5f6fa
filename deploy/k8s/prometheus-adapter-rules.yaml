# prometheus-adapter rule behind bi3d-serve's HorizontalPodAutoscaler (deploy/k8s/base/hpa.yaml).
#
# Not part of the kustomize overlays: prometheus-adapter is cluster infrastructure, configured once
# by its owner. This is its configuration ConfigMap (the one the adapter reads with
# --config=/etc/adapter/config.yaml); merge the rule into the existing `rules:` list rather than
# replacing the ConfigMap, then restart the adapter so it re-reads the file:
#
#   kubectl -n monitoring rollout restart deployment prometheus-adapter
#
# With the prometheus-community/prometheus-adapter Helm chart, put the same list item under
# `rules.custom:` in the chart's values instead (the chart renders this ConfigMap itself).
#
# What it serves: the custom metric `bi3d_inflight_requests` for pods in the
# custom.metrics.k8s.io/v1beta1 API, per pod = the sum over both transports (http, grpc) of the
# server's gauge, averaged over 2 minutes so a burst of one scrape does not trigger a scale-up. The
# HPA averages it over the Deployment's pods and compares it with its target (32 per pod in the
# base, 8 in the CPU overlay). The name is kept identical to the series, so dashboards, alerts and
# the HPA all speak of one metric.
#
# Check it once deployed (namespace bi3d as in the overlays):
#   kubectl get --raw \
#     "/apis/custom.metrics.k8s.io/v1beta1/namespaces/bi3d/pods/*/bi3d_inflight_requests" | jq .
#
# The series must carry namespace and pod labels, which the Prometheus Operator adds to targets
# discovered through the ServiceMonitor (deploy/k8s/base/servicemonitor.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter
  namespace: monitoring
  labels:
    app.kubernetes.io/name: prometheus-adapter
    app.kubernetes.io/component: metrics-adapter
data:
  config.yaml: |
    rules:
      - seriesQuery: 'bi3d_inflight_requests{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace:
              resource: namespace
            pod:
              resource: pod
        name:
          matches: "^bi3d_inflight_requests$"
          as: "bi3d_inflight_requests"
        metricsQuery: 'sum by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[2m]))'
