# Ingress to the pods only on the service ports: 8000 (HTTP API, /metrics for Prometheus, probes)
# and 8001 (gRPC). Any source may connect; restrict with `from:` (namespaceSelector/podSelector)
# where the clients are known. Kubelet probes come from the node and are allowed by most CNIs
# regardless. Egress is not restricted: the server makes no outbound connections of its own.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bi3d-serve
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
  policyTypes:
    - Ingress
  ingress:
    - ports:
        - protocol: TCP
          port: 8000
        - protocol: TCP
          port: 8001
