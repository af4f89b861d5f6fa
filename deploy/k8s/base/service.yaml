# Two Services over the same pods:
#
# bi3d-serve (ClusterIP): HTTP and gRPC through kube-proxy. kube-proxy balances *connections*, not
# requests, and a gRPC client multiplexes every call over one long-lived HTTP/2 connection, so each
# gRPC client sticks to one pod for the connection's lifetime (new pods added by the HPA get no gRPC
# traffic from existing clients). HTTP/1.1 clients with keep-alive behave alike, less severely.
# Options, best first:
#   1. Client-side balancing over bi3d-serve-headless (below): gRPC clients dial
#      dns:///bi3d-serve-headless.<namespace>.svc.cluster.local:8001 with the round_robin policy
#      (e.g. {"loadBalancingConfig": [{"round_robin": {}}]}) and re-resolve as pods come and go;
#      keepalive (BI3D_GRPC_KEEPALIVE_S) notices dead pods.
#   2. An L7 proxy or service mesh that balances per request (Envoy/Gateway API GRPCRoute, Istio,
#      Linkerd); appProtocol kubernetes.io/h2c tells it the port speaks cleartext HTTP/2.
#   3. As a stopgap, clients that reconnect periodically (max connection age).
apiVersion: v1
kind: Service
metadata:
  name: bi3d-serve
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: bi3d-serve
    app.kubernetes.io/instance: bi3d-serve
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
# Headless: DNS returns one A record per ready pod, for client-side gRPC load balancing. Not ready
# pods (warming up, draining after SIGTERM) are left out of DNS. Labelled so the ServiceMonitor
# skips it (the pods would otherwise be scraped twice).
apiVersion: v1
kind: Service
metadata:
  name: bi3d-serve-headless
  labels:
    bi3d-serve/headless: "true"
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: bi3d-serve
    app.kubernetes.io/instance: bi3d-serve
  ports:
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
