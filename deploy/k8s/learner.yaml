# The learner of a run: exactly one pod (replicas 1, Recreate: never two learners, and the
# ReadWriteOnce volume is released before the next pod starts), with a PersistentVolumeClaim
# for runs/ (checkpoints, metrics). A restarted pod resumes from runs/<run>/checkpoint.pt
# when one exists.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: marl-runs
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: learner
spec:
  accessModes:
    - ReadWriteOnce
  resources:
    requests:
      storage: 10Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-learner
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: learner
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000          # makes the volume writable, the Secret readable, by marl
      terminationGracePeriodSeconds: 60   # time for a last checkpoint on SIGTERM
      containers:
        - name: learner
          image: marl-zenoh:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: MARL_RUN        # run name: keys marl/<run>/..., files in runs/<run>;
              value: default        # the run the Secret marl-secrets was made for
            - name: MARL_RUN_SECRET_FILE   # signs weights and control (docs/robustness.md)
              value: /etc/marl-secret/run.secret
          # `marl learner` refuses a run dir that holds a checkpoint unless --resume is
          # given, and --resume needs one: pick by what is on the volume.
          command: ["/bin/sh", "-c"]
          args:
            - >-
              set -- learner --config /etc/marl/simple_speaker_listener.toml
              --connect tcp/marl-router:7447 --run "$MARL_RUN" --run-dir "runs/$MARL_RUN"
              --zenoh-config /etc/marl-secret/client-learner.json5;
              if [ -f "runs/$MARL_RUN/checkpoint.pt" ]; then set -- "$@" --resume; fi;
              exec marl "$@"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi      # replay capacity 1e6 transitions; raise with the config's
          volumeMounts:
            - name: runs
              mountPath: /app/runs
            - name: config
              mountPath: /etc/marl
              readOnly: true
            - name: secrets
              mountPath: /etc/marl-secret
              readOnly: true
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: marl-runs
        - name: config
          configMap:
            name: marl-config
        - name: secrets         # the learner's login and the run secret (see router.yaml)
          secret:
            secretName: marl-secrets
            defaultMode: 0440
            items:
              - key: client-learner.json5
                path: client-learner.json5
              - key: run.secret
                path: run.secret
