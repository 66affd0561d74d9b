#!/bin/sh
# Certificates for mutual TLS in the compose stack (docker/compose.tls.yml), with openssl:
#
#   docker/make-tls.sh SCENARIO DIR
#
# writes DIR/ca.pem (a fresh CA; its key ca.key stays in DIR), and DIR/<role>.pem and
# DIR/<role>.key for the router, gcu, recorder and every UAV id of SCENARIO, each signed by
# the CA for DNS:router, DNS:localhost and IP:127.0.0.1 (what the clients dial), for server and
# client use; keys mode 0600. Needs the host's .venv (PYTHON, default .venv/bin/python) for
# the scenario's UAV ids.
set -eu
SCENARIO=${1:?usage: docker/make-tls.sh SCENARIO DIR}
DIR=${2:?usage: docker/make-tls.sh SCENARIO DIR}
HERE=$(cd "$(dirname "$0")" && pwd)
PYTHON=${PYTHON:-$HERE/../.venv/bin/python}
ids=$("$PYTHON" "$HERE/compose_env.py" "$SCENARIO" | sed -n 's/^DCUAV_UAV[0-9]*_ID=//p' | tr -d "'")
umask 077
mkdir -p "$DIR"
cd "$DIR"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
    -keyout ca.key -out ca.pem -subj "/CN=dcuav CA" 2>/dev/null
printf "subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n" > ext.cnf
for role in router gcu recorder $ids; do
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$role.key" \
        -subj "/CN=$role" -out "$role.csr" 2>/dev/null
    openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 365 \
        -extfile ext.cnf -out "$role.pem" 2>/dev/null
    rm -f "$role.csr"
done
rm -f ext.cnf ca.srl
chmod 0644 ca.pem
echo "make-tls: CA and certificates of router gcu recorder $ids in $DIR"
