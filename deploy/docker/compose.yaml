# A whole run in containers: one router, one learner, N workers (+ a monitor on demand).
#
#   cd deploy/docker
#   docker compose up --build -d                 # router, learner, 2 workers
#   docker compose up -d --scale worker=6        # more (or fewer) workers, at any time
#   docker compose run --rm monitor              # live view (profile "tools")
#   docker compose run --rm monitor monitor --connect tcp/router:7447 --once --json
#   docker compose logs -f learner
#   docker compose down                          # the runs volume stays; `down -v` drops it
#
# Workers on other machines join the same run by connecting to this host's port 7447:
#   marl worker --config configs/simple_speaker_listener.toml --connect tcp/<this-host>:7447
#
# Variables (shell or deploy/docker/.env): MARL_RUN (run name, default "default"),
# MARL_CONFIG (run config inside the image, default configs/simple_speaker_listener.toml),
# MARL_ENVS (envs per worker, default 8), MARL_PORT (published router port, default 7447),
# MARL_RUN_SECRET (required: the run secret every process signs with).
# The run configs are mounted from ../../configs, so an edit there needs only a restart.
# With credentials and access control: add -f compose.auth.yaml (see that file).

name: marl

x-marl: &marl
  image: marl-zenoh:latest
  build:
    context: ../..
    dockerfile: deploy/docker/Dockerfile
  init: true          # a tiny init as PID 1: signals reach marl, zombies are reaped
  environment:
    # The run secret signing weights and control (docs/robustness.md): required, e.g.
    #   echo "MARL_RUN_SECRET=$(openssl rand -hex 32)" > .env
    MARL_RUN_SECRET: ${MARL_RUN_SECRET:?set MARL_RUN_SECRET (see deploy/README.md)}
  stop_grace_period: 30s
  restart: unless-stopped

services:
  router:
    <<: *marl
    command:
      - router
      - --config
      - deploy/zenoh/router.json5
      - --listen
      - tcp/0.0.0.0:7447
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
    # `marl learner` refuses to overwrite a run dir holding a checkpoint and --resume needs
    # one, so a restarted container resumes only when there is something to resume.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        set -- learner --config "${MARL_CONFIG:-configs/simple_speaker_listener.toml}"
        --connect tcp/router:7447 --run "${MARL_RUN:-default}"
        --run-dir "runs/${MARL_RUN:-default}";
        if [ -f "runs/${MARL_RUN:-default}/checkpoint.pt" ]; then set -- "$$@" --resume; fi;
        exec marl "$$@"
    volumes:
      - runs:/app/runs
      - ../../configs:/app/configs:ro
    depends_on:
      router:
        condition: service_healthy

  worker:
    <<: *marl
    command:
      - worker
      - --config
      - ${MARL_CONFIG:-configs/simple_speaker_listener.toml}
      - --connect
      - tcp/router:7447
      - --run
      - ${MARL_RUN:-default}
      - --envs
      - "${MARL_ENVS:-8}"
    volumes:
      - ../../configs:/app/configs:ro
    deploy:
      replicas: 2
    depends_on:
      router:
        condition: service_healthy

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
    depends_on:
      router:
        condition: service_healthy

volumes:
  runs:
