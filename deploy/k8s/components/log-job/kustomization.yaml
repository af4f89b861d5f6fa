# Depth for a fleet's recorded drives: an Indexed Job (job-log-depth.yaml) runs bi3d-log once per
# line of logs.txt (index i takes line i+1: an MCAP file or a rosbag2 folder under the claim's in/)
# against the in-cluster Service, so the server's Deployment and its HPA carry the load, and writes
# out/<log>.depth.mcap on the same claim. Each index retries on its own (backoffLimitPerIndex) and
# resumes its partial output (--resume); a corrupt or truncated log (bi3d-log exit 65) fails its
# index at once, keeping the frames before the damage. docs/logs.md shows a run.
#
# The claim bi3d-logs (pvc-logs.yaml) is ReadWriteMany because the Job's pods on several nodes read
# and write it (NFS, CephFS, EFS, Filestore, Azure Files, or a CSI object-store mount such as
# Mountpoint for S3 or gcsfuse): set its storageClassName. Set `completions` in job-log-depth.yaml
# to the number of lines of logs.txt (deploy/check.sh checks they agree). A Job's spec cannot
# change: delete the finished Job before applying a new list (kubectl delete job bi3d-log-depth).
#
# Use it from an overlay (overlays/cpu-logs-shared does):
#   components:
#     - ../../components/log-job
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - pvc-logs.yaml
  - job-log-depth.yaml

configMapGenerator:
  # (generated objects get no labels from the overlays: given here)
  # the list of logs, one per line, relative to the claim's in/
  - name: bi3d-log-list
    files:
      - logs.txt
    options:
      labels:
        app.kubernetes.io/name: bi3d-serve
        app.kubernetes.io/instance: bi3d-serve
        app.kubernetes.io/component: log-depth
  # bi3d-log's settings as its BI3D_LOG_* environment variables (bi3d-log --help)
  - name: bi3d-log-config
    envs:
      - log.env
    options:
      labels:
        app.kubernetes.io/name: bi3d-serve
        app.kubernetes.io/instance: bi3d-serve
        app.kubernetes.io/component: log-depth
