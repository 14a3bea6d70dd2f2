#!/bin/sh
# Make a throw-away test CA, a router certificate and client certificates for
# router-tls.json5 / client-tls.json5. For tests and trials only: use your own PKI
# for anything that matters.
#
# usage: deploy/zenoh/make-test-certs.sh [OUT_DIR] [ROUTER_NAMES]
#   OUT_DIR       where to write the files (default: deploy/zenoh/certs)
#   ROUTER_NAMES  subjectAltName entries of the router certificate: every name or IP
#                 that clients will put in --connect tls/<name>:7448
#                 (default: DNS:localhost,IP:127.0.0.1,DNS:marl-router)
#   DAYS          validity in days, from the environment (default: 365)
#
# Writes: ca.pem ca-key.pem  router.pem router-key.pem  client.pem client-key.pem
#         and one <role>.pem/<role>-key.pem per role in ROLES (default: "learner worker monitor"),
#         each with CN=<role> (usable as cert_common_names subjects in an access_control section).
set -eu

OUT=${1:-deploy/zenoh/certs}
NAMES=${2:-DNS:localhost,IP:127.0.0.1,DNS:marl-router}
DAYS=${DAYS:-365}
ROLES=${ROLES:-"learner worker monitor"}

mkdir -p "$OUT"
umask 077

# Test CA (EC P-256 key, self-signed).
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
  -days "$DAYS" -subj "/CN=marl-test-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -keyout "$OUT/ca-key.pem" -out "$OUT/ca.pem" 2>/dev/null

# sign NAME CN EXTENSIONS: key NAME-key.pem, certificate NAME.pem signed by the CA.
sign() {
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=$2" -keyout "$OUT/$1-key.pem" -out "$OUT/$1.csr" 2>/dev/null
  printf '%s\n' "$3" > "$OUT/$1.ext"
  openssl x509 -req -in "$OUT/$1.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca-key.pem" \
    -CAcreateserial -days "$DAYS" -extfile "$OUT/$1.ext" -out "$OUT/$1.pem" 2>/dev/null
  rm -f "$OUT/$1.csr" "$OUT/$1.ext"
}

sign router marl-router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth
subjectAltName=$NAMES"

CLIENT_EXT="basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
sign client marl-client "$CLIENT_EXT"
for role in $ROLES; do
  sign "$role" "$role" "$CLIENT_EXT"
done
rm -f "$OUT/ca.srl"
chmod 644 "$OUT"/*.pem
chmod 600 "$OUT"/*-key.pem

echo "wrote test CA and certificates to $OUT"
