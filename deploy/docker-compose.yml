# rowpilot in containers: one container per service, plus the Zenoh router and the
# simulator standing in for the hardware (docs/design.md, "Deployment";
# docs/containers.md maps the layout to a vehicle IPC).
#
#   deploy/make-sim-certs.sh            # once: the laptop link's throwaway CA and certificate
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.laptop.yml build
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.laptop.yml up
#   rowpilot monitor --vehicle orchard1 --zenoh-config deploy/certs/laptop-client.json5 \
#       --connect tls/127.0.0.1:7448                     # engage from the dashboard
# The wheeled tractor: ROWPILOT_VEHICLE=tractor ROWPILOT_MISSION=tractor.json
#   ROWPILOT_SPEED_KMH=5 and `--profile wheeled up router sim gnss navigator steering
#   bridge-can supervisor`. Offline (no registry, no package index in the build):
#   sudo deploy/build-base-image.sh, deploy/make-wheelhouse.sh, then build with
#   ROWPILOT_BASE=rowpilot-base:bookworm.
#
# Mission: the navigator reads /etc/rowpilot/missions/$ROWPILOT_MISSION (default
# mission.json) from the host directory $ROWPILOT_MISSION_DIR (default
# deploy/missions/: the demo's two rows; files readable by uid 10001); without one
# it exits 2 (a configuration error). Its local frame's origin, $ROWPILOT_ORIGIN
# (default 39.9,116.3,50, the shipped missions'), is given to the gnss service and
# the simulator, so that positions and the path share one frame. The simulated
# vehicle stands at the row's start until every service of the vehicle config's
# [launch] list is up (sim --hold-until-up), then drives at $ROWPILOT_SPEED_KMH.
#
# Zenoh: the router uses the IPC's config (user/password and access control,
# /etc/rowpilot/zenoh/router-ipc.json5 and users.txt in the image); every service
# logs in as its own user with its own file, deploy/zenoh/clients/<service>.json5
# (in the image under /opt/rowpilot/deploy/), as on the IPC, and its healthcheck
# with the same file (the router's with clients/router.json5, a read-only login).
# Each connects to tcp/router:7447 explicitly; multicast scouting is off in every
# file. The example passwords are fine here: nothing leaves the compose network,
# and no port of this file is published. deploy/docker-compose.laptop.yml adds the
# router's tls listener for the laptop ("monitor" over tls, as on the field
# network), published on the host's 127.0.0.1 only.
#
# Devices: the simulator makes pseudo-terminals (GNSS, compass, RS232 steering
# controller, slcan CAN adapter of the ECU) and puts stable symlinks to them in
# /run/rowpilot/devices (the "devices" volume), which the readers open. A pty lives
# in the devpts instance of the process that made it, and Docker gives each container
# its own: so the sim and the readers also mount one shared devpts instance (the
# "ptys" volume) on /dev/pts, where the symlinks point.
#
# Users: every container runs as the image's rowpilot user (uid/gid 10001); each
# named volume starts as a copy of the image's folder (owner and mode), so the
# devices, state and keys volumes belong to that user, keys 0700.
#
# Health: each service is healthy while its liveliness token
# rowpilot/<vehicle>/health/<service> is present and it still publishes its
# diagnostics (python -m rowpilot.services.health --require-diag).
#
# Restarts: "on-failure" restarts a container whose process dies (a crash, the OOM
# killer) at once, then with Docker's back-off; unlike systemd's
# RestartPreventExitStatus=2 it also retries a configuration error. `docker kill`
# and `docker stop` are an operator's stops: Docker applies no restart policy
# after them (docker-kill(1)); `docker-compose start SERVICE` brings it back.
#
# CI validates this file with `docker-compose config`, runs every service's
# command and healthcheck as a local process (tests/test_deploy.py), and runs the
# whole simulation on a private Docker engine to mission complete
# (tests/test_compose_docker.py).

x-service: &service
  image: rowpilot:latest
  networks: [rowpilot]
  restart: on-failure
  environment:
    PYTHONUNBUFFERED: "1"

# Docker runs the first check one interval after the start (Docker 20.10 has no
# start_interval), and a service waiting on service_healthy starts only then:
# 3 s keeps "up" to engaged near 30 s; a check costs about 0.13 s of CPU.
x-health: &health
  interval: 3s
  timeout: 8s
  retries: 3
  start_period: 30s

x-after-router: &after-router
  router:
    condition: service_healthy

x-after-sim: &after-sim
  router:
    condition: service_healthy
  sim:
    condition: service_healthy

services:
  router:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        # The offline base of deploy/build-base-image.sh: ROWPILOT_BASE=rowpilot-base:bookworm
        BASE: ${ROWPILOT_BASE:-python:3.11-slim-bookworm}
    command: >-
      rowpilot router
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /etc/rowpilot/zenoh/router-ipc.json5
      --listen tcp/0.0.0.0:7447
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service router
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/router.json5
        --connect tcp/127.0.0.1:7447 --timeout 5 --require-diag

  sim:
    <<: *service
    depends_on: *after-router
    command: >-
      rowpilot sim
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/sim.json5
      --connect tcp/router:7447
      --device-dir /run/rowpilot/devices
      --origin ${ROWPILOT_ORIGIN:-39.9,116.3,50}
      --speed-kmh ${ROWPILOT_SPEED_KMH:-2}
      --hold-until-up
    volumes:
      - devices:/run/rowpilot/devices
      - ptys:/dev/pts
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service sim
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/sim.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  gnss:
    <<: *service
    depends_on: *after-sim
    command: >-
      rowpilot gnss
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/gnss.json5
      --connect tcp/router:7447
      --port /run/rowpilot/devices/gnss
      --origin ${ROWPILOT_ORIGIN:-39.9,116.3,50}
    volumes:
      - devices:/run/rowpilot/devices:ro
      - ptys:/dev/pts
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service gnss
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/gnss.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  compass:
    <<: *service
    depends_on: *after-sim
    command: >-
      rowpilot compass
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/compass.json5
      --connect tcp/router:7447
      --port /run/rowpilot/devices/compass
    volumes:
      - devices:/run/rowpilot/devices:ro
      - ptys:/dev/pts
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service compass
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/compass.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  navigator:
    <<: *service
    depends_on: *after-router
    command: >-
      rowpilot navigator
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/navigator.json5
      --connect tcp/router:7447
      --mission /etc/rowpilot/missions/${ROWPILOT_MISSION:-mission.json}
    volumes:
      # The field's mission (a rowpilot-mission JSON file) comes from the host.
      - ${ROWPILOT_MISSION_DIR:-./missions}:/etc/rowpilot/missions:ro
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service navigator
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/navigator.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  steering:
    <<: *service
    depends_on: *after-router
    command: >-
      rowpilot steering
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/steering.json5
      --connect tcp/router:7447
    volumes:
      - keys:/var/lib/rowpilot/keys
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service steering
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/steering.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  # Tracked sprayer: the RS232 steering controller (the sim's "steering" device).
  bridge-serial:
    <<: *service
    depends_on: *after-sim
    command: >-
      rowpilot bridge-serial
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/bridge-serial.json5
      --connect tcp/router:7447
      --port /run/rowpilot/devices/steering
    volumes:
      - devices:/run/rowpilot/devices:ro
      - ptys:/dev/pts
      - keys:/var/lib/rowpilot/keys
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service bridge-serial
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/bridge-serial.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  # Wheeled tractor: the CAN steering ECU behind the sim's slcan adapter ("ecu").
  bridge-can:
    <<: *service
    profiles: [wheeled]
    depends_on: *after-sim
    command: >-
      rowpilot bridge-can
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/bridge-can.json5
      --connect tcp/router:7447
      --can-interface slcan --can-channel /run/rowpilot/devices/ecu
    volumes:
      - devices:/run/rowpilot/devices:ro
      - ptys:/dev/pts
      - keys:/var/lib/rowpilot/keys
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service bridge-can
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/bridge-can.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

  supervisor:
    <<: *service
    depends_on: *after-router
    command: >-
      rowpilot supervisor
      --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
      --zenoh-config /opt/rowpilot/deploy/zenoh/clients/supervisor.json5
      --connect tcp/router:7447
    volumes:
      # The append-only event log (supervisor.event_log) outlives the container.
      - state:/var/lib/rowpilot
      # The grant key, shared with steering and the bridges (docs/security.md).
      - keys:/var/lib/rowpilot/keys
    healthcheck:
      <<: *health
      test: >-
        python -m rowpilot.services.health --service supervisor
        --config /opt/rowpilot/deploy/vehicles/${ROWPILOT_VEHICLE:-orchard-sprayer}.toml
        --zenoh-config /opt/rowpilot/deploy/zenoh/clients/supervisor.json5
        --connect tcp/router:7447 --timeout 5 --require-diag

networks:
  rowpilot: {}

volumes:
  # Stable device names from the simulator: gnss, compass, steering (tracked), ecu (wheeled, slcan).
  devices: {}
  # One devpts instance shared by the sim and the readers (see the top of the file).
  ptys:
    driver: local
    driver_opts:
      type: devpts
      device: devpts
      o: newinstance,ptmxmode=0666
  # /var/lib/rowpilot: the supervisor's event log.
  state: {}
  # /var/lib/rowpilot/keys: the vehicle's grant key (supervisor, steering, bridges).
  keys: {}
