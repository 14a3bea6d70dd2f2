# Override for compose.yaml: the router requires a user and password and restricts each
# role (deploy/zenoh/router-auth.json5); every process logs in as its role.
#
#   cp ../zenoh/credentials.txt.example ../zenoh/credentials.txt
#   # change the passwords in ../zenoh/credentials.txt AND the matching
#   # ../zenoh/client-{learner,worker,monitor}.json5 (they are mounted over the image's copies)
#   docker compose -f compose.yaml -f compose.auth.yaml up -d
#   docker compose -f compose.yaml -f compose.auth.yaml run --rm monitor
#
# Workers on other machines then need --zenoh-config deploy/zenoh/client-worker.json5 with
# the worker password.

services:
  router:
    command:
      - router
      - --config
      - deploy/zenoh/router-auth.json5
      - --listen
      - tcp/0.0.0.0:7447
    volumes:
      # router-auth.json5 names deploy/zenoh/credentials.txt, relative to /app.
      - ../zenoh/credentials.txt:/app/deploy/zenoh/credentials.txt:ro

  learner:
    command:
      - >-
        set -- learner --config "${MARL_CONFIG:-configs/simple_speaker_listener.toml}"
        --connect tcp/router:7447 --run "${MARL_RUN:-default}"
        --run-dir "runs/${MARL_RUN:-default}"
        --zenoh-config deploy/zenoh/client-learner.json5;
        if [ -f "runs/${MARL_RUN:-default}/checkpoint.pt" ]; then set -- "$$@" --resume; fi;
        exec marl "$$@"
    volumes:
      - ../zenoh/client-learner.json5:/app/deploy/zenoh/client-learner.json5:ro

  worker:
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
      - --zenoh-config
      - deploy/zenoh/client-worker.json5
    volumes:
      - ../zenoh/client-worker.json5:/app/deploy/zenoh/client-worker.json5:ro

  monitor:
    command:
      - monitor
      - --connect
      - tcp/router:7447
      - --run
      - ${MARL_RUN:-default}
      - --zenoh-config
      - deploy/zenoh/client-monitor.json5
    volumes:
      - ../zenoh/client-monitor.json5:/app/deploy/zenoh/client-monitor.json5:ro
