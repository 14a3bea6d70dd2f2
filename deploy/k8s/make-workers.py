#!/usr/bin/env python3
"""Write the Kubernetes manifests of a run's rollout workers: one Deployment per worker slot.

deploy/k8s/workers.yaml is this script's output for two slots:

    python3 deploy/k8s/make-workers.py 2 > deploy/k8s/workers.yaml

Slot w<i> is Deployment marl-worker-w<i> (one pod), which mounts only its own login of the
Secret marl-secrets, client-worker-w<i>.json5 (user worker-w<i>@<run>, which may write only
worker w<i>'s keys), and runs `marl worker --id w<i>`. Every pod of one Deployment shares its
pod template, so one login per worker takes one Deployment per worker. The Secret must hold the
slots asked for: deploy/make-secrets.sh DIR RUN WORKERS makes WORKERS of them (default 4).

Scale by applying more or fewer slots, at any time:

    python3 deploy/k8s/make-workers.py 4 | kubectl apply -f -
    kubectl delete deployment/marl-worker-w3

Only the Python standard library is used, so this runs wherever python3 does.
"""

from __future__ import annotations

import argparse
import re
import sys

NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")  # marl_zenoh.wire.valid_name's rule

HEAD = """\
# Rollout workers: one Deployment per worker slot, each with its own login (a worker's login
# may write only its own worker id's keys). Made by deploy/k8s/make-workers.py; more slots:
#   python3 deploy/k8s/make-workers.py N | kubectl apply -f -
# (the Secret must hold N worker logins: deploy/make-secrets.sh DIR RUN N). A worker that joins
# gets the latest weights at once; one that leaves costs only its unsent batch.
"""

SLOT = """\
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marl-worker-{id}
  labels:
    app.kubernetes.io/name: marl
    app.kubernetes.io/component: worker
    marl/worker: {id}
spec:
  replicas: 1             # one process per login: a second pod would be a second {id}
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: marl
      app.kubernetes.io/component: worker
      marl/worker: {id}
  template:
    metadata:
      labels:
        app.kubernetes.io/name: marl
        app.kubernetes.io/component: worker
        marl/worker: {id}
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
              value: {run}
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
            - {id}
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
              - key: client-worker-{id}.json5
                path: client-worker.json5
              - key: run.secret
                path: run.secret
"""


def manifests(slots: int, run: str) -> str:
    return HEAD + "---\n".join(SLOT.format(id=f"w{i}", run=run) for i in range(slots))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("slots", type=int, nargs="?", default=2, help="worker slots w0 .. (default 2)")
    ap.add_argument("--run", default="default", help="the run (MARL_RUN; default: default)")
    a = ap.parse_args()
    if not 1 <= a.slots <= 256:
        ap.error(f"slots {a.slots}: give 1 to 256")
    if not NAME.match(a.run):
        ap.error(f"run name {a.run!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    sys.stdout.write(manifests(a.slots, a.run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
