#!/usr/bin/env bash
# A stand-in for python:3.11-slim made from Debian packages alone, for machines that
# reach Debian's and PyPI's servers but no container registry (the CI machines):
# Debian bookworm (minbase) with its python3 (3.11.2), and a venv at /usr/local, so
# that `python` and `pip` are where python:3.11-slim has them and `pip install` writes
# into /usr/local as there. Run as root: base.sh IMAGE_NAME (needs buildah, debootstrap).
#
# build.sh names the image by a hash of this file and of the CA bundle copied below,
# so editing this file makes the next build remake the base, and nothing else does.
set -euo pipefail
image=${1:?usage: base.sh IMAGE_NAME}
suite=bookworm
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
ca_bundle=/etc/ssl/certs/ca-certificates.crt

rootfs=$(mktemp -d "${TMPDIR:-/tmp}/gimbal-mc-base.XXXXXX")
ctr=""
cleanup() {
    [ -n "$ctr" ] && buildah rm "$ctr" >/dev/null 2>&1 || true
    rm -rf --one-file-system "$rootfs"
}
trap cleanup EXIT

debootstrap --variant=minbase "$suite" "$rootfs" "$mirror" >&2
cp /etc/resolv.conf "$rootfs/etc/resolv.conf"
# no daemons may start inside the chroot while packages are installed
printf '#!/bin/sh\nexit 101\n' > "$rootfs/usr/sbin/policy-rc.d"
chmod +x "$rootfs/usr/sbin/policy-rc.d"
chroot "$rootfs" env DEBIAN_FRONTEND=noninteractive apt-get update >&2
chroot "$rootfs" env DEBIAN_FRONTEND=noninteractive \
    apt-get install -y --no-install-recommends python3 python3-venv ca-certificates >&2
chroot "$rootfs" python3 -m venv /usr/local >&2
# The build reaches PyPI through whatever TLS the machine's own trust store accepts (an
# intercepting proxy's CA included), so pip inside the image uses the host's bundle.
mkdir -p "$rootfs/etc/ssl/certs"
cp "$ca_bundle" "$rootfs/etc/ssl/certs/gimbal-mc-build-ca.crt"
printf '[global]\ncert = /etc/ssl/certs/gimbal-mc-build-ca.crt\n' > "$rootfs/etc/pip.conf"
chroot "$rootfs" apt-get clean
rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs/usr/sbin/policy-rc.d" "$rootfs/etc/resolv.conf" \
    "$rootfs"/var/cache/debconf/*-old "$rootfs"/var/log/*.log
: > "$rootfs/etc/resolv.conf"

ctr=$(buildah from scratch)
mnt=$(buildah mount "$ctr")
cp -a "$rootfs/." "$mnt/"
buildah umount "$ctr" >/dev/null
# the configuration python:3.11-slim's image has
buildah config --env PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin \
    --env LANG=C.UTF-8 --cmd python3 "$ctr"
buildah commit --quiet "$ctr" "$image" >/dev/null
echo "$image"
