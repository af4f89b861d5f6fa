# The server talks to no Kubernetes API: its own identity, with no token mounted.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: bi3d-serve
automountServiceAccountToken: false
