#!/bin/sh
# Make the secrets of one run for the shipped compose and Kubernetes files: the router's
# access-control config, a random password per user, one Zenoh client config per role carrying
# its password, and the run secret that signs weights and control.
#
# usage: deploy/make-secrets.sh [OUT_DIR] [RUN]
#   OUT_DIR  where to write (default: deploy/secrets beside this script; git and the Docker
#            build ignore it). Refuses to overwrite an existing bundle: running processes would
#            lose their logins.
#   RUN      the run name, --run / MARL_RUN (default: default). Users are <role>@RUN.
#
# Writes (mode 0600):
#   router-auth.json5   the router config: deploy/zenoh/router-auth.json5 for the run
#                       `default`, else the output of deploy/zenoh/make-router-auth.py --run RUN
#   credentials.txt     the router's dictionary: one `user:password` line per user
#   client-learner.json5 client-worker.json5 client-evaluator.json5 client-monitor.json5
#                       --zenoh-config files, each logging in as <role>@RUN
#   run.secret          MARL_RUN_SECRET_FILE for the learner, workers and evaluator
#
# Compose reads the bundle from deploy/secrets (MARL_SECRETS overrides it); Kubernetes takes it as
# one Secret: kubectl create secret generic marl-secrets --from-file=deploy/secrets/
set -eu

HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${1:-$HERE/secrets}
RUN=${2:-default}
ROLES="learner worker evaluator monitor"

case $RUN in
  *[!A-Za-z0-9_.-]* | "") echo "run name '$RUN': use 1-64 of A-Z a-z 0-9 _ . -" >&2; exit 2 ;;
esac
if [ ${#RUN} -gt 64 ]; then
  echo "run name '$RUN': at most 64 characters" >&2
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

if [ "$RUN" = default ]; then
  cp "$HERE/zenoh/router-auth.json5" "$OUT/router-auth.json5"
else
  "${PYTHON:-python3}" "$HERE/zenoh/make-router-auth.py" --run "$RUN" -o "$OUT/router-auth.json5"
fi

: > "$OUT/credentials.txt"
for role in $ROLES; do
  password=$(random_hex)
  echo "$role@$RUN:$password" >> "$OUT/credentials.txt"
  # The template's user is <role>@default, its password change-me-<role>.
  sed -e "s|$role@default|$role@$RUN|g" -e "s|run \`default\`|run \`$RUN\`|g" \
      -e "s|password: \"change-me-$role\"|password: \"$password\"|" \
      "$HERE/zenoh/client-$role.json5" > "$OUT/client-$role.json5"
  if ! grep -q "password: \"$password\"" "$OUT/client-$role.json5" \
      || ! grep -q "user: \"$role@$RUN\"" "$OUT/client-$role.json5"; then
    echo "could not set the password in $OUT/client-$role.json5" >&2
    exit 1
  fi
done
random_hex > "$OUT/run.secret"
chmod 600 "$OUT"/*

echo "wrote the secrets of run '$RUN' to $OUT:"
ls "$OUT"
echo "The containers run as uid 1000: if yours is not 1000, make the files readable to it."
