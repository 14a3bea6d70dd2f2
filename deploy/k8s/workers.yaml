# Rollout workers: a Deployment of interchangeable pods. Scale at any time:
#   kubectl scale deployment/marl-worker --replicas=N
# A worker that joins gets the latest weights at once; one that leaves costs only its
# unsent batch. Each pod's worker id defaults to <pod name>-<pid>.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-worker
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000          # the Secret's files (mode 0440) are readable by the marl user
      terminationGracePeriodSeconds: 15
      containers:
        - name: worker
          image: marl-zenoh:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: MARL_RUN        # must match the learner's (and the Secret's run)
              value: default
            - name: MARL_RUN_SECRET_FILE   # signs weights and control (docs/robustness.md)
              value: /etc/marl-secret/run.secret
          args:
            - worker
            - --config
            - /etc/marl/simple_speaker_listener.toml
            - --connect
            - tcp/marl-router:7447
            - --run
            - $(MARL_RUN)
            - --envs
            - "8"
            - --zenoh-config
            - /etc/marl-secret/client-worker.json5
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: config
              mountPath: /etc/marl
              readOnly: true
            - name: secrets
              mountPath: /etc/marl-secret
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: marl-config
        - name: secrets         # the worker login and the run secret (see router.yaml)
          secret:
            secretName: marl-secrets
            defaultMode: 0440
            items:
              - key: client-worker.json5
                path: client-worker.json5
              - key: run.secret
                path: run.secret
