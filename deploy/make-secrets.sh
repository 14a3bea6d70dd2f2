#!/bin/sh
# Make the secrets of one run for the shipped compose and Kubernetes files: the router's
# access-control config, a random password per user, one Zenoh client config per user carrying
# its password, and the run secret that signs weights and control.
#
# usage: deploy/make-secrets.sh [OUT_DIR] [RUN] [WORKERS]
#   OUT_DIR  where to write (default: deploy/secrets beside this script; git and the Docker
#            build ignore it). Refuses to overwrite an existing bundle: running processes would
#            lose their logins.
#   RUN      the run name, --run / MARL_RUN (default: default). Users are <role>@RUN.
#   WORKERS  how many worker slots (default 4): one login per worker, worker-w<i>@RUN for
#            i = 0 .. WORKERS-1, each of which may write only the keys of worker id w<i>
#            (`marl worker --id w<i>`). A worker's login cannot pose as another worker.
#
# Writes (mode 0600):
#   router-auth.json5   the router config: deploy/zenoh/make-router-auth.py --run RUN
#                       --workers RUN=w0,...
#   credentials.txt     the router's dictionary: one `user:password` line per user
#   client-learner.json5 client-evaluator.json5 client-monitor.json5
#   client-worker-w0.json5 ... client-worker-w<WORKERS-1>.json5
#                       --zenoh-config files, each logging in as its user
#   run.secret          MARL_RUN_SECRET_FILE for the learner, workers and evaluator
#
# Compose reads the bundle from deploy/secrets (MARL_SECRETS overrides it); Kubernetes takes it as
# one Secret: kubectl create secret generic marl-secrets --from-file=deploy/secrets/
set -eu

HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-$HERE/secrets}
RUN=${2:-default}
WORKERS=${3:-4}

case $RUN in
  *[!A-Za-z0-9_.-]* | "") echo "run name '$RUN': use 1-64 of A-Z a-z 0-9 _ . -" >&2; exit 2 ;;
esac
if [ ${#RUN} -gt 64 ]; then
  echo "run name '$RUN': at most 64 characters" >&2
  exit 2
fi
case $WORKERS in
  *[!0-9]* | "" | 0*) echo "workers '$WORKERS': give a number of worker slots, 1 to 256" >&2; exit 2 ;;
esac
if [ "$WORKERS" -gt 256 ]; then
  echo "workers '$WORKERS': at most 256 slots" >&2
  exit 2
fi
if [ -e "$OUT/credentials.txt" ]; then
  echo "$OUT already holds a bundle; remove it first to make a new one" >&2
  exit 1
fi

# 32 random bytes as hex, from the kernel.
random_hex() {
  od -An -N32 -tx1 /dev/urandom | tr -d ' \n'
}

umask 077
mkdir -p "$OUT"

IDS=$(i=0; while [ "$i" -lt "$WORKERS" ]; do printf 'w%d ' "$i"; i=$((i + 1)); done)
"${PYTHON:-python3}" "$HERE/zenoh/make-router-auth.py" --run "$RUN" \
  --workers "$RUN=$(echo $IDS | tr ' ' ',')" -o "$OUT/router-auth.json5"

# One client file per user, from its role's template, whose user is <role>@default and password
# change-me-<role> (the worker's: slot w0's, worker-w0@default and change-me-worker-w0).
client() {  # client ROLE USER FILE
  template=$1@default
  if [ "$1" = worker ]; then template=worker-w0@default; fi
  placeholder=change-me-${template%@default}
  password=$(random_hex)
  echo "$2:$password" >> "$OUT/credentials.txt"
  sed -e "s|$template|$2|g" -e "s|run \`default\`|run \`$RUN\`|g" \
      -e "s|password: \"$placeholder\"|password: \"$password\"|" \
      "$HERE/zenoh/client-$1.json5" > "$OUT/$3"
  if ! grep -q "password: \"$password\"" "$OUT/$3" || ! grep -q "user: \"$2\"" "$OUT/$3"; then
    echo "could not set the password in $OUT/$3" >&2
    exit 1
  fi
}

: > "$OUT/credentials.txt"
client learner "learner@$RUN" client-learner.json5
for id in $IDS; do
  client worker "worker-$id@$RUN" "client-worker-$id.json5"
done
client evaluator "evaluator@$RUN" client-evaluator.json5
client monitor "monitor@$RUN" client-monitor.json5
random_hex > "$OUT/run.secret"
chmod 600 "$OUT"/*

echo "wrote the secrets of run '$RUN' ($WORKERS worker slots, w0 to w$((WORKERS - 1))) to $OUT:"
ls "$OUT"
echo "The containers run as uid 1000: if yours is not 1000, make the files readable to it."
