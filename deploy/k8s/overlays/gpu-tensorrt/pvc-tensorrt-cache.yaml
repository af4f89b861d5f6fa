# TensorRT engine and timing cache, shared by the replicas (ReadWriteMany: NFS, CephFS, EFS,
# Filestore, Azure Files, ...). storageClassName is left to the cluster's default: set the RWX class
# of your cluster here. A few hundred MB suffice for the shipped model; 5Gi leaves room for more
# warm-up resolutions and bundles.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: bi3d-serve-tensorrt-cache
spec:
  accessModes:
    - ReadWriteMany
  volumeMode: Filesystem
  resources:
    requests:
      storage: 5Gi
