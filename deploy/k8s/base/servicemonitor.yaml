# Prometheus Operator: scrape /metrics (Prometheus text format 0.0.4) on the Service port `http`.
# Many installations (kube-prometheus-stack) only pick up ServiceMonitors with their release label,
# e.g. `release: prometheus`: add it in an overlay if yours does.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: bi3d-serve
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
    # Not the headless Service: same pods, they would be scraped twice.
    matchExpressions:
      - key: bi3d-serve/headless
        operator: DoesNotExist
  endpoints:
    - port: http
      path: /metrics
      scheme: http
      interval: 15s
      scrapeTimeout: 10s
