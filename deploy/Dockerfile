# One image for every rowpilot container (deploy/docker-compose.yml picks the
# sub-command). Build from the repository root:
#   docker build -f deploy/Dockerfile -t rowpilot:latest .
#
# Layout inside the image, the same as on a vehicle IPC (deploy/INSTALL.md):
#   /opt/rowpilot              the source tree (vehicle configs in deploy/vehicles/)
#   /etc/rowpilot/zenoh/       router-ipc.json5, service-client.json5, users.txt
#   /run/rowpilot/devices      the simulator's device symlinks (a shared volume)
#   /var/lib/rowpilot          state: the supervisor's event log (a volume)
FROM python:3.11-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# A fixed uid, so that files on shared volumes (device symlinks, event log) have
# one owner whichever container wrote them.
RUN groupadd --system --gid 10001 rowpilot \
 && useradd --system --uid 10001 --gid rowpilot --groups dialout \
        --home-dir /var/lib/rowpilot --shell /usr/sbin/nologin rowpilot

WORKDIR /opt/rowpilot

# The folders mapped into the rowpilot package (pyproject.toml [tool.setuptools]).
COPY pyproject.toml README.md ./
COPY rowpilot ./rowpilot
COPY protocol ./protocol
COPY services ./services
COPY bridge ./bridge
COPY sim ./sim
RUN pip install ".[sim]"

COPY deploy ./deploy
# The example credentials in users.txt / clients/*.json5 must be replaced for
# anything but the simulator (deploy/INSTALL.md, Users and passwords).
RUN install -d -m 0755 /etc/rowpilot/zenoh \
 && install -m 0644 deploy/zenoh/router-ipc.json5 deploy/zenoh/laptop-client.json5 /etc/rowpilot/zenoh/ \
 && install -m 0640 -g rowpilot deploy/zenoh/users.txt /etc/rowpilot/zenoh/ \
 && install -d -o rowpilot -g rowpilot /run/rowpilot/devices /var/lib/rowpilot /var/lib/rowpilot/keys

USER rowpilot

# No default service: every compose service names its command.
CMD ["rowpilot", "--help"]
