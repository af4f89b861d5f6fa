# bi3d-log over a list of logs: index i takes line i+1 of logs.txt.
apiVersion: batch/v1
kind: Job
metadata:
  name: bi3d-log-depth
  labels:
    app.kubernetes.io/name: bi3d-serve
    app.kubernetes.io/instance: bi3d-serve
    app.kubernetes.io/component: log-depth
spec:
  completionMode: Indexed
  # one index per line of logs.txt
  completions: 3
  # logs at once; the server replicas (HPA) carry the frames
  parallelism: 3
  backoffLimitPerIndex: 3
  podFailurePolicy:
    rules:
      # a corrupt or truncated log: retrying cannot help (its output keeps the frames before it)
      - action: FailIndex
        onExitCodes:
          containerName: bi3d-log
          operator: In
          values: [65]
      # a node drained or a pod preempted is not the log's fault
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
            status: "True"
  ttlSecondsAfterFinished: 604800
  template:
    metadata:
      labels:
        # not the server's labels: its Services must never route to these pods
        app.kubernetes.io/name: bi3d-log
        app.kubernetes.io/instance: bi3d-log-depth
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: bi3d-log
          # the server's image carries bi3d-log (deploy/docker/Dockerfile.cpu)
          image: bi3d-serve:cpu
          command: ["/bin/bash", "-c"]
          args:
            - |
              set -euo pipefail
              log="$(sed -n "$((JOB_COMPLETION_INDEX + 1))p" /etc/bi3d-log/logs.txt)"
              [[ -n "$log" ]] || { echo "no line $((JOB_COMPLETION_INDEX + 1)) in logs.txt" >&2; exit 65; }
              out="/data/out/${log%/}"
              out="${out%.mcap}.depth.mcap"
              mkdir -p "$(dirname "$out")"
              exec /usr/local/bin/bi3d-log --input "/data/in/$log" --output "$out" --resume
          envFrom:
            - configMapRef:
                name: bi3d-log-config
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: logs
              mountPath: /data/in
              subPath: in
              readOnly: true
            - name: logs
              mountPath: /data/out
              subPath: out
            - name: list
              mountPath: /etc/bi3d-log
              readOnly: true
      volumes:
        - name: logs
          persistentVolumeClaim:
            claimName: bi3d-logs
        - name: list
          configMap:
            name: bi3d-log-list
