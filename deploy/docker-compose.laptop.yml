# The laptop link of the compose simulation, added to deploy/docker-compose.yml:
# the router also listens on tls (7448 in its container), published on the host's
# loopback only, with the IPC's certificate and key from $ROWPILOT_CERTS_DIR
# (ipc.pem, ipc.key: deploy/INSTALL.md, "Certificates"; the key readable by uid
# 10001, the image's rowpilot user). The laptop's tool then runs on the host:
#
#   ROWPILOT_CERTS_DIR=$PWD/certs docker-compose -f deploy/docker-compose.yml \
#       -f deploy/docker-compose.laptop.yml up -d
#   rowpilot monitor --vehicle orchard1 --zenoh-config laptop-client.json5 \
#       --connect tls/127.0.0.1:7448
#
# (laptop-client.json5 with root_ca_certificate naming the CA that signed ipc.pem;
# the certificate's subject alternative names must hold IP:127.0.0.1.) The router's
# access control gives the "monitor" user, on this tls link only, read access and
# the supervisor/engage query; the services' tcp port is never published.
services:
  router:
    command: >-
      rowpilot router
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /etc/rowpilot/zenoh/router-ipc.json5
      --listen tcp/0.0.0.0:7447
      --listen tls/0.0.0.0:7448
    ports:
      - "127.0.0.1:${ROWPILOT_LAPTOP_PORT:-7448}:7448"
    volumes:
      - ${ROWPILOT_CERTS_DIR:-./certs}:/etc/rowpilot/zenoh/certs:ro
