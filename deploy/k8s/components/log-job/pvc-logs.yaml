# The drives in (in/) and their depth out (out/): read and written by the Job's pods on any node.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: bi3d-logs
  labels:
    app.kubernetes.io/name: bi3d-serve
    app.kubernetes.io/instance: bi3d-serve
    app.kubernetes.io/component: log-depth
spec:
  accessModes:
    - ReadWriteMany
  # storageClassName: nfs-client    # a ReadWriteMany class of the cluster
  resources:
    requests:
      storage: 500Gi
