#!/usr/bin/env bash
# Throwaway TLS material for the compose simulation's laptop link
# (deploy/docker-compose.laptop.yml): a CA, the router's certificate for the
# address the host dials (127.0.0.1, the published port; and localhost), and a
# laptop-client.json5 that trusts that CA and dials tls/127.0.0.1:PORT:
#
#   deploy/make-sim-certs.sh                    # -> deploy/certs/ (what the overlay mounts)
#   deploy/make-sim-certs.sh DIR [PORT]         # another directory / published port (7448)
#
# then rowpilot monitor --vehicle orchard1 --zenoh-config deploy/certs/laptop-client.json5 \
#                      --connect tls/127.0.0.1:7448
#
# For the simulator only: on a vehicle make the IPC's certificate for its field
# address and keep the CA's key elsewhere (deploy/INSTALL.md, "4. Certificates").
# The router runs as uid/gid 10001 in its container: as root this makes ipc.key
# group 10001, mode 0640; otherwise mode 0644 (anyone on this machine can read it).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
dir="${1:-$here/certs}"
port="${2:-7448}"
command -v openssl >/dev/null 2>&1 || { echo "make-sim-certs: needs the openssl command" >&2; exit 2; }
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
cd "$dir"
ec=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)
openssl req -x509 -new "${ec[@]}" -keyout ca.key -out ca.pem -days 30 -sha256 \
  -subj "/CN=rowpilot simulation CA" \
  -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign 2>/dev/null
openssl req -new "${ec[@]}" -keyout ipc.key -out ipc.csr -subj "/CN=rowpilot-sim-router" 2>/dev/null
printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n' > ipc.ext
openssl x509 -req -in ipc.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 30 -sha256 \
  -extfile ipc.ext -out ipc.pem 2>/dev/null
rm -f ipc.csr ipc.ext ca.srl
chmod 0600 ca.key
chmod 0644 ca.pem ipc.pem
if [ "$(id -u)" = 0 ]; then
  chgrp 10001 ipc.key && chmod 0640 ipc.key
else
  chmod 0644 ipc.key
fi
chmod 0755 "$dir"
# The laptop's login: deploy/zenoh/laptop-client.json5 with this CA and address.
sed -e "s#tls/192.168.10.1:7448#tls/127.0.0.1:$port#" \
    -e "s#\"/etc/rowpilot/zenoh/certs/ca.pem\"#\"$dir/ca.pem\"#" \
    "$here/zenoh/laptop-client.json5" > laptop-client.json5
grep -q "$dir/ca.pem" laptop-client.json5 || { echo "make-sim-certs: laptop-client.json5 not rewritten" >&2; exit 1; }
printf '*\n' > .gitignore
echo "make-sim-certs: $dir (ca.pem, ipc.pem, ipc.key, laptop-client.json5 for tls/127.0.0.1:$port)" >&2
