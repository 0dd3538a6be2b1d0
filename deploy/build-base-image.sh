#!/usr/bin/env bash
# The offline base image for deploy/Dockerfile, made from Debian's packages, for a
# machine that cannot pull python:3.11-slim-bookworm from a registry (a farm on a
# poor connection, an air-gapped CI). Needs root, debootstrap and a Debian mirror
# (or an apt proxy) reachable over http:
#
#   sudo deploy/build-base-image.sh                  # -> image rowpilot-base:bookworm
#   docker build -f deploy/Dockerfile --build-arg BASE=rowpilot-base:bookworm -t rowpilot:latest .
#
# What it holds: Debian bookworm "minbase" with python3 and python3-venv (Python
# 3.11, the same minor version as python:3.11-slim-bookworm), apt's lists, the
# docs, man pages and locales removed. No compiler.
#
# Environment:
#   ROWPILOT_DEBIAN_MIRROR  the mirror (default http://deb.debian.org/debian)
#   ROWPILOT_BASE_TARBALL   a file for the root file system as a tar: imported if it
#                           exists, else written there after debootstrap (a cache:
#                           debootstrap takes about a minute, the import seconds)
#   DOCKER                  the docker command (default: docker; DOCKER_HOST applies)
set -euo pipefail
image="${1:-rowpilot-base:bookworm}"
mirror="${ROWPILOT_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
tarball="${ROWPILOT_BASE_TARBALL:-}"
docker="${DOCKER:-docker}"

import() {
  # The image's config: what python:3.11-slim-bookworm sets that we rely on.
  $docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    --message "rowpilot offline base: debootstrap --variant=minbase bookworm + python3, python3-venv" \
    - "$image" >/dev/null
}

if [ -n "$tarball" ] && [ -s "$tarball" ]; then
  import < "$tarball"
  echo "build-base-image: $image imported from $tarball" >&2
  exit 0
fi

if [ "$(id -u)" != 0 ]; then
  echo "build-base-image: debootstrap needs root" >&2
  exit 2
fi
if ! command -v debootstrap >/dev/null 2>&1; then
  echo "build-base-image: debootstrap is not installed (apt-get install debootstrap)" >&2
  exit 2
fi

root="$(mktemp -d "${TMPDIR:-/tmp}/rowpilot-base.XXXXXX")"
trap 'rm -rf "$root"' EXIT
t0=$SECONDS
debootstrap --variant=minbase --include=python3,python3-venv bookworm "$root" "$mirror" >"$root.log" 2>&1 || {
  tail -20 "$root.log" >&2; rm -f "$root.log"
  echo "build-base-image: debootstrap failed (mirror $mirror)" >&2
  exit 1
}
rm -f "$root.log"
# Nothing a running container needs: package lists and caches, docs, man pages,
# locales (C.UTF-8 is built into glibc).
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/* "$root"/var/cache/debconf/*-old \
       "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
       "$root"/usr/share/locale/* "$root"/var/log/*.log "$root"/var/log/apt/* \
       "$root"/tmp/* "$root"/root/.cache
# No services start inside a container; debootstrap's resolv.conf is the host's.
: > "$root/etc/resolv.conf"
# mktemp made the directory 0700: it becomes the image's "/", which every user
# must be able to traverse.
chmod 0755 "$root"
echo "build-base-image: debootstrap done in $((SECONDS - t0)) s ($(du -sh "$root" | cut -f1))" >&2
if [ -n "$tarball" ]; then
  mkdir -p "$(dirname "$tarball")"
  tar --numeric-owner -C "$root" -cf "$tarball.tmp" . && mv "$tarball.tmp" "$tarball"
  import < "$tarball"
else
  tar --numeric-owner -C "$root" -c . | import
fi
echo "build-base-image: $image ready ($((SECONDS - t0)) s)" >&2
