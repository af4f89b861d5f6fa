# The cpu overlay plus the log Job (components/log-job): the server's Deployment and HPA, and an
# Indexed Job running bi3d-log over logs.txt against them. Set the claim's ReadWriteMany
# storageClassName and the Job's completions first.
#
#   kubectl apply -k deploy/k8s/overlays/cpu-logs-shared
#   kubectl -n bi3d get job bi3d-log-depth -w
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bi3d

resources:
  - ../cpu

components:
  - ../../components/log-job
