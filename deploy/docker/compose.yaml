# A whole run in containers: one router, one learner, N workers (+ a monitor on demand), with
# login and access control: the router runs router-auth.json5, every process logs in as its role
# and may touch only its run's keys, and every process of the run holds the run secret.
#
#   deploy/make-secrets.sh                       # once: the secrets, into deploy/secrets/
#   cd deploy/docker
#   docker compose up --build -d                 # router, learner, workers w0 and w1
#   docker compose up -d worker-w2 worker-w3     # more workers (slots w2, w3), at any time
#   docker compose stop worker-w3                # fewer
#   docker compose run --rm monitor              # live view (profile "tools")
#   docker compose run --rm monitor monitor --connect tcp/router:7447 --once --json \
#       --zenoh-config /run/secrets/zenoh-client-monitor.json5
#   docker compose logs -f learner
#   docker compose down                          # the runs volume stays; `down -v` drops it
#
# The secrets (deploy/make-secrets.sh writes them, mode 0600; the containers run as uid 1000,
# which must be able to read them) are mounted per service, each service getting only its own:
#   router   router-auth.json5 (its config) and credentials.txt (the users and passwords)
#   learner  client-learner.json5 and run.secret
#   worker-wI  client-worker-wI.json5 (its own login: it may write only worker wI's keys) and
#            run.secret
#   monitor  client-monitor.json5
# Each worker slot needs its own login: the bundle has 4 (w0 to w3). For more, make the bundle
# with more slots (deploy/make-secrets.sh DIR RUN 8) and add services worker-w4 ... as copies of
# worker-w3, with their secrets below. A worker on another machine takes a free slot of the same
# bundle (its login and the run secret), with that slot's id:
#   MARL_RUN_SECRET_FILE=deploy/secrets/run.secret marl worker --config ... --id w3 \
#       --connect tcp/<this-host>:7447 --zenoh-config deploy/secrets/client-worker-w3.json5
#
# Variables (shell or deploy/docker/.env): MARL_RUN (run name, default "default"; it must be the
# run the secrets were made for: deploy/make-secrets.sh DIR RUN), MARL_SECRETS (the secrets'
# folder, default ../secrets), MARL_CONFIG (run config inside the image, default
# configs/simple_speaker_listener.toml), MARL_ENVS (envs per worker, default 8), MARL_PORT
# (published router port, default 7447). The run configs are mounted from ../../configs, so an
# edit there needs only a restart.

name: marl

x-marl: &marl
  image: marl-zenoh:latest
  build:
    context: ../..
    dockerfile: deploy/docker/Dockerfile
  init: true          # a tiny init as PID 1: signals reach marl, zombies are reaped
  stop_grace_period: 30s
  restart: unless-stopped

# What signs weights and control (docs/robustness.md); the learner and workers read it from the
# file MARL_RUN_SECRET_FILE names.
x-run-secret: &run-secret
  MARL_RUN_SECRET_FILE: /run/secrets/marl-run-secret

# A rollout worker; each slot below sets its MARL_WORKER_ID and mounts its own login.
x-worker: &worker
  <<: *marl
  entrypoint: ["/bin/sh", "-c"]
  command:
    - >-
      set -- worker --config "${MARL_CONFIG:-configs/simple_speaker_listener.toml}"
      --connect tcp/router:7447 --run "${MARL_RUN:-default}" --envs "${MARL_ENVS:-8}"
      --id "$$MARL_WORKER_ID" --zenoh-config /run/secrets/zenoh-client-worker.json5;
      exec marl "$$@"
  volumes:
    - ../../configs:/app/configs:ro
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *marl
    command:
      - router
      - --config
      - /run/secrets/zenoh-router.json5
      - --listen
      - tcp/0.0.0.0:7447
    secrets:
      - source: zenoh-router
        target: zenoh-router.json5      # zenoh reads a config by its extension
      # router-auth.json5 names deploy/zenoh/credentials.txt, relative to /app.
      - source: zenoh-credentials
        target: /app/deploy/zenoh/credentials.txt
    ports:
      - "${MARL_PORT:-7447}:7447"
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s

  learner:
    <<: *marl
    environment: *run-secret
    # `marl learner` refuses to overwrite a run dir holding a checkpoint and --resume needs
    # one, so a restarted container resumes only when there is something to resume.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        set -- learner --config "${MARL_CONFIG:-configs/simple_speaker_listener.toml}"
        --connect tcp/router:7447 --run "${MARL_RUN:-default}"
        --run-dir "runs/${MARL_RUN:-default}"
        --zenoh-config /run/secrets/zenoh-client-learner.json5;
        if [ -f "runs/${MARL_RUN:-default}/checkpoint.pt" ]; then set -- "$$@" --resume; fi;
        exec marl "$$@"
    secrets:
      - source: zenoh-client-learner
        target: zenoh-client-learner.json5
      - marl-run-secret
    volumes:
      - runs:/app/runs
      - ../../configs:/app/configs:ro
    depends_on:
      router:
        condition: service_healthy

  # One service per worker slot of the bundle (deploy/make-secrets.sh makes 4: w0 to w3). Each
  # mounts only its own login, which may write only its own worker id's keys, and runs with that
  # --id. w0 and w1 start with `up`; w2 and w3 (profile "more-workers") when named.
  worker-w0:
    <<: *worker
    environment: {<<: *run-secret, MARL_WORKER_ID: w0}
    secrets:
      - {source: zenoh-client-worker-w0, target: zenoh-client-worker.json5}
      - marl-run-secret
  worker-w1:
    <<: *worker
    environment: {<<: *run-secret, MARL_WORKER_ID: w1}
    secrets:
      - {source: zenoh-client-worker-w1, target: zenoh-client-worker.json5}
      - marl-run-secret
  worker-w2:
    <<: *worker
    profiles: ["more-workers"]
    environment: {<<: *run-secret, MARL_WORKER_ID: w2}
    secrets:
      - {source: zenoh-client-worker-w2, target: zenoh-client-worker.json5}
      - marl-run-secret
  worker-w3:
    <<: *worker
    profiles: ["more-workers"]
    environment: {<<: *run-secret, MARL_WORKER_ID: w3}
    secrets:
      - {source: zenoh-client-worker-w3, target: zenoh-client-worker.json5}
      - marl-run-secret

  monitor:
    <<: *marl
    profiles: ["tools"]
    restart: "no"
    stdin_open: true
    tty: true
    command:
      - monitor
      - --connect
      - tcp/router:7447
      - --run
      - ${MARL_RUN:-default}
      - --zenoh-config
      - /run/secrets/zenoh-client-monitor.json5
    secrets:
      - source: zenoh-client-monitor
        target: zenoh-client-monitor.json5
    depends_on:
      router:
        condition: service_healthy

# Files of the bundle deploy/make-secrets.sh writes. Without them nothing runs: Docker refuses
# the mount of a missing file (older Compose versions mount an empty folder instead, which the
# router and the clients then refuse as a config).
secrets:
  zenoh-router:
    file: ${MARL_SECRETS:-../secrets}/router-auth.json5
  zenoh-credentials:
    file: ${MARL_SECRETS:-../secrets}/credentials.txt
  zenoh-client-learner:
    file: ${MARL_SECRETS:-../secrets}/client-learner.json5
  zenoh-client-worker-w0:
    file: ${MARL_SECRETS:-../secrets}/client-worker-w0.json5
  zenoh-client-worker-w1:
    file: ${MARL_SECRETS:-../secrets}/client-worker-w1.json5
  zenoh-client-worker-w2:
    file: ${MARL_SECRETS:-../secrets}/client-worker-w2.json5
  zenoh-client-worker-w3:
    file: ${MARL_SECRETS:-../secrets}/client-worker-w3.json5
  zenoh-client-monitor:
    file: ${MARL_SECRETS:-../secrets}/client-monitor.json5
  marl-run-secret:
    file: ${MARL_SECRETS:-../secrets}/run.secret

volumes:
  runs:
