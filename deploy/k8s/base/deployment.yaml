apiVersion: apps/v1
kind: Deployment
metadata:
  name: bi3d-serve
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count. A value here would be
  # re-applied on every `kubectl apply` and fight the autoscaler.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: bi3d-serve
      app.kubernetes.io/instance: bi3d-serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the current capacity during a rollout: a new pod must pass its startupProbe
      # (warm-up) before an old one goes.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bi3d-serve
        app.kubernetes.io/instance: bi3d-serve
      annotations:
        kubectl.kubernetes.io/default-container: bi3d-server
    spec:
      serviceAccountName: bi3d-serve
      automountServiceAccountToken: false
      # Must exceed BI3D_DRAIN_DELAY_S + BI3D_SHUTDOWN_GRACE_S (5 + 25) with room for the exit:
      # the kubelet sends SIGKILL when it runs out.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Volumes (the TensorRT cache PVC) become writable by the server's group.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      # Spread replicas over nodes so one node's loss takes out one replica, not several.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: bi3d-serve
              app.kubernetes.io/instance: bi3d-serve
      containers:
        - name: bi3d-server
          image: bi3d-serve:cpu
          imagePullPolicy: IfNotPresent
          # The image's ENTRYPOINT is the server itself (exec form, PID 1), so SIGTERM reaches it;
          # all settings come from the ConfigMap.
          envFrom:
            - configMapRef:
                name: bi3d-serve-config
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 8001
              protocol: TCP
          # startupProbe gates the other two until the model is loaded and warmed up (/readyz
          # turns 200). CPU warm-up takes seconds: 24 x 5 s = 2 minutes. The GPU overlays raise
          # it (TensorRT builds engines on a first start).
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 24
          # /readyz is 503 during warm-up and from SIGTERM on: the pod leaves the endpoints at once.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            successThreshold: 1
            failureThreshold: 2
          # /healthz is 200 while the process serves; a wedged process is restarted after 30 s.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              # The host-memory budget (BI3D_MEMORY_BUDGET_MB, unset) defaults to 80 % of this
              # limit, read from the container's cgroup (memory.max): 3.2 GiB, of which the idle
              # server holds about 0.15 GiB; a request predicted to peak above the rest gets 413,
              # one that finds it held 429. Set BI3D_MEMORY_BUDGET_MB in server.env to override.
              memory: 4Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            privileged: false
            capabilities:
              drop:
                - ALL
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        # The root filesystem is read-only; scratch space for the server and the libraries.
        - name: tmp
          emptyDir:
            sizeLimit: 512Mi
