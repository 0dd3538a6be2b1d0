# One image for every rowpilot container (deploy/docker-compose.yml picks the
# sub-command). Build from the repository root:
#   docker build -f deploy/Dockerfile -t rowpilot:latest .
# Offline (no registry, no package index from inside a build; deploy/INSTALL.md,
# "Containers"):
#   sudo deploy/build-base-image.sh          # rowpilot-base:bookworm from Debian packages
#   deploy/make-wheelhouse.sh                # the wheels, into deploy/wheelhouse/
#   docker build -f deploy/Dockerfile --build-arg BASE=rowpilot-base:bookworm -t rowpilot:latest .
#
# Layout inside the image, the same as on a vehicle IPC (deploy/INSTALL.md;
# docs/containers.md):
#   /opt/rowpilot/venv         rowpilot's wheel and its dependencies (on PATH)
#   /opt/rowpilot/deploy       vehicles/ (configs) and zenoh/ (clients/<service>.json5)
#   /etc/rowpilot/zenoh/       router-ipc.json5, laptop-client.json5, users.txt
#   /run/rowpilot/devices      the simulator's device symlinks (a shared volume)
#   /var/lib/rowpilot          state: the supervisor's event log (a volume)
#   /var/lib/rowpilot/keys     the vehicle's grant key, 0700 (a volume)

# Any Debian-like image with python3 (3.11) and its venv module.
ARG BASE=python:3.11-slim-bookworm

# -- build: the image's files in one tree, /stage ----------------------------------------
# Few layers on purpose: with the vfs storage driver (an engine inside a VM or
# container) every layer is a full copy of the file system below it.
FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
# The checkout as .dockerignore leaves it: pyproject.toml, README.md, the folders
# mapped into the rowpilot package, deploy/ (with the wheelhouse).
COPY . /src
WORKDIR /src
# pip builds rowpilot's wheel from the source and installs it (never editable) into
# the venv, from the wheelhouse alone when it has wheels; pip itself is then
# removed (the image installs nothing at run time). A fixed uid/gid 10001, so that
# files on shared volumes (device symlinks, event log, grant key, the shared devpts)
# have one owner whichever container wrote them. Each named volume starts as a
# copy of the image's folder, owner and mode included: the mount points below give
# the volumes their owner (rowpilot) and modes (keys 0700).
RUN set -eu; \
    if ls deploy/wheelhouse/*.whl >/dev/null 2>&1; then set -- --no-index --find-links deploy/wheelhouse; fi; \
    python3 -m venv /opt/rowpilot/venv; \
    /opt/rowpilot/venv/bin/pip install --quiet "$@" ".[sim]"; \
    /opt/rowpilot/venv/bin/python -c "import rowpilot.cli, zenoh, numpy"; \
    /opt/rowpilot/venv/bin/pip uninstall --quiet --yes pip setuptools wheel; \
    find /opt/rowpilot/venv -name '*.pyi' -delete; \
    groupadd --system --gid 10001 rowpilot; \
    useradd --system --uid 10001 --gid rowpilot --groups dialout \
        --home-dir /var/lib/rowpilot --no-create-home --shell /usr/sbin/nologin rowpilot; \
    s=/stage; \
    install -d -m 0755 $s/etc $s/opt/rowpilot/deploy $s/run $s/var/lib; \
    cp -a /etc/passwd /etc/group /etc/shadow /etc/gshadow $s/etc/; \
    mv /opt/rowpilot/venv $s/opt/rowpilot/venv; \
    cp -r deploy/vehicles deploy/zenoh $s/opt/rowpilot/deploy/; \
    install -d -m 0755 $s/etc/rowpilot $s/etc/rowpilot/zenoh $s/etc/rowpilot/zenoh/certs $s/etc/rowpilot/missions; \
    install -m 0644 deploy/zenoh/router-ipc.json5 deploy/zenoh/laptop-client.json5 $s/etc/rowpilot/zenoh/; \
    install -m 0640 -g rowpilot deploy/zenoh/users.txt $s/etc/rowpilot/zenoh/; \
    install -d -m 0755 -o rowpilot -g rowpilot $s/run/rowpilot $s/run/rowpilot/devices $s/var/lib/rowpilot; \
    install -d -m 0700 -o rowpilot -g rowpilot $s/var/lib/rowpilot/keys

# -- the image: the base and one layer ---------------------------------------------------
FROM ${BASE}
# The example credentials in users.txt / clients/*.json5 must be replaced for
# anything but the simulator (deploy/INSTALL.md, Users and passwords).
COPY --from=build /stage /
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PATH=/opt/rowpilot/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
WORKDIR /opt/rowpilot
USER rowpilot

# No default service: every compose service names its command.
CMD ["rowpilot", "--help"]
