# CPU inference: requests equal to limits (Guaranteed QoS), so with the kubelet's static CPU manager
# policy the pod gets 4 exclusive cores, and ONNX Runtime's 4 intra-op threads (BI3D_INTRA_THREADS)
# are never throttled by the CFS quota mid-batch. Memory covers the default batch sizes at the
# warm-up resolution; watch container_memory_working_set_bytes before raising batch sizes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bi3d-serve
spec:
  template:
    spec:
      containers:
        - name: bi3d-server
          resources:
            requests:
              cpu: "4"
              memory: 3Gi
            limits:
              cpu: "4"
              # the host-memory budget defaults to 80 % of it (2.4 GiB, from the cgroup): a 1080p
              # binary request peaks at about 1.1 GB, so two run at once and a third waits for 429's
              # Retry-After; 1080p full mode (2.4 GB) is refused with 413 until this is raised
              memory: 3Gi
