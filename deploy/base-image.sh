#!/usr/bin/env bash
# A Python 3.11 base image made on this machine, for building the project's image where no image
# registry is reachable (docs/deployment.md, "Offline, or behind a proxy"):
#
#   deploy/base-image.sh [IMAGE]      # default cosim-python:3.11-bookworm; talks to $DOCKER_HOST
#
# Debian bookworm (minbase variant, security updates included) with python3 (3.11), python3-venv,
# python-is-python3 and ca-certificates, made by mmdebstrap (root, and the Debian mirror reachable
# as apt reaches it) and loaded with `docker import`. The certificates this host added to its own
# trust (/usr/local/share/ca-certificates/*.crt, e.g. the CA of a TLS-intercepting proxy) are copied
# in, so that pip inside the build trusts what the host's pip trusts. They differ per machine: they
# stay in this machine's cache and image, never in the repository.
#
# The root file system is cached as a tarball keyed on the package list and those certificates, in
# $COSIM_BASE_CACHE, else /var/cache/cosim-e2e (root) or ~/.cache/cosim-e2e; delete it to refresh the
# packages. Mirror: $COSIM_DEBIAN_MIRROR (default http://deb.debian.org). Exit status 3: no mmdebstrap.
set -euo pipefail

IMAGE=${1:-cosim-python:3.11-bookworm}
MIRROR=${COSIM_DEBIAN_MIRROR:-http://deb.debian.org}
PACKAGES=python3,python3-venv,python-is-python3,ca-certificates
CAS=(/usr/local/share/ca-certificates/*.crt)
[ -e "${CAS[0]}" ] || CAS=()
if [ -n "${COSIM_BASE_CACHE:-}" ]; then CACHE=$COSIM_BASE_CACHE
elif [ "$(id -u)" = 0 ]; then CACHE=/var/cache/cosim-e2e
else CACHE=${XDG_CACHE_HOME:-$HOME/.cache}/cosim-e2e
fi

# no Recommends, no documentation, manual pages or translations; no fsync per file (a tarball);
# /usr merged by mmdebstrap's own hook (apt's choice otherwise, the usrmerge package, pulls in perl)
args=(--variant=minbase --include="$PACKAGES" --aptopt='APT::Install-Recommends "false"'
      --dpkgopt='path-exclude=/usr/share/doc/*' --dpkgopt='path-include=/usr/share/doc/*/copyright'
      --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/info/*'
      --dpkgopt='path-exclude=/usr/share/locale/*' --dpkgopt=force-unsafe-io)
[ ! -d /usr/share/mmdebstrap/hooks/merged-usr ] || args+=(--hook-dir=/usr/share/mmdebstrap/hooks/merged-usr)
if [ ${#CAS[@]} -gt 0 ]; then
    args+=(--customize-hook="copy-in ${CAS[*]} /usr/local/share/ca-certificates"
           --customize-hook='chroot "$1" update-ca-certificates')
fi
sources=("deb $MIRROR/debian bookworm main" "deb $MIRROR/debian bookworm-updates main"
         "deb $MIRROR/debian-security bookworm-security main")

# the cache key: everything that makes the tarball (the command line, the certificates' contents)
key=$( { printf '%s\n' "${args[@]}" "${sources[@]}"; [ ${#CAS[@]} -eq 0 ] || cat "${CAS[@]}"; } | sha256sum | cut -c1-16)
tarball=$CACHE/rootfs-bookworm-$key.tar

if [ "$(docker image inspect --format '{{index .Config.Labels "cosim.base"}}' "$IMAGE" 2>/dev/null)" = "$key" ]; then
    echo "base-image: $IMAGE is up to date ($key)"
    exit 0
fi
if [ -s "$tarball" ]; then
    echo "base-image: cached root file system $tarball"
else
    command -v mmdebstrap >/dev/null || { echo "base-image: mmdebstrap is needed (apt-get install mmdebstrap)" >&2; exit 3; }
    mkdir -p "$CACHE"
    rm -f "$CACHE"/rootfs-bookworm-*.tar "$CACHE"/partial-*.tar  # older keys, broken attempts
    mmdebstrap "${args[@]}" bookworm "$CACHE/partial-$key.tar" "${sources[@]}"
    mv "$CACHE/partial-$key.tar" "$tarball"
fi
# what python:3.11-slim sets and the Dockerfile relies on: PATH (an imported image has none), LANG
docker import --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' --change "LABEL cosim.base=$key" --change 'CMD ["python3"]' \
    "$tarball" "$IMAGE" >/dev/null
echo "base-image: $IMAGE from $tarball"
