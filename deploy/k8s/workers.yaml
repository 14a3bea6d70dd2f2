# Rollout workers: one Deployment per worker slot, each with its own login (a worker's login
# may write only its own worker id's keys). Made by deploy/k8s/make-workers.py; more slots:
#   python3 deploy/k8s/make-workers.py N | kubectl apply -f -
# (the Secret must hold N worker logins: deploy/make-secrets.sh DIR RUN N). A worker that joins
# gets the latest weights at once; one that leaves costs only its unsent batch.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-worker-w0
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: worker
    marl/worker: w0
spec:
  replicas: 1             # one process per login: a second pod would be a second w0
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: worker
      marl/worker: w0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: worker
        marl/worker: w0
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
            - --id
            - w0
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
        - name: secrets         # this slot's login and the run secret (see router.yaml)
          secret:
            secretName: marl-secrets
            defaultMode: 0440
            items:
              - key: client-worker-w0.json5
                path: client-worker.json5
              - key: run.secret
                path: run.secret
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-worker-w1
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: worker
    marl/worker: w1
spec:
  replicas: 1             # one process per login: a second pod would be a second w1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: worker
      marl/worker: w1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: worker
        marl/worker: w1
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
            - --id
            - w1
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
        - name: secrets         # this slot's login and the run secret (see router.yaml)
          secret:
            secretName: marl-secrets
            defaultMode: 0440
            items:
              - key: client-worker-w1.json5
                path: client-worker.json5
              - key: run.secret
                path: run.secret
