#!/bin/sh
# Install the ROV vision companion on a Debian-family computer (Raspberry Pi OS or Debian
# bookworm, Ubuntu; armhf, arm64 or amd64) without compiling numpy or OpenCV.
#
#   sudo deploy/install.sh [--prefix DIR] [--opencv auto|debian|pypi] [--systemd]
#
# --opencv debian: Debian's python3-numpy and python3-opencv from apt, and a venv made with
#   --system-site-packages so that the companion uses them; pip then installs only the
#   pure-Python and wheel-only packages (pymavlink, pyserial, aiohttp).
# --opencv pypi: a plain venv and pip's opencv-python-headless and numpy wheels (amd64, arm64).
# --opencv auto (default): debian where apt-get is at hand (the only route on 32-bit ARM,
#   where PyPI has no numpy or OpenCV wheel), pypi elsewhere.
# --systemd: also the service route of README.md: the user `companion`, /etc/companion,
#   the unit systemd/companion.service, enabled (started once you have edited the config).
set -eu

SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/companion
OPENCV=auto
SYSTEMD=0
PYTHON=${PYTHON:-}

die() { echo "install.sh: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX=${2:?--prefix needs a directory}; shift 2 ;;
    --opencv) OPENCV=${2:?--opencv needs auto, debian or pypi}; shift 2 ;;
    --systemd) SYSTEMD=1; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
case "$OPENCV" in auto|debian|pypi) ;; *) die "--opencv is auto, debian or pypi, not $OPENCV" ;; esac
if [ "$OPENCV" = auto ]; then
  if command -v apt-get >/dev/null 2>&1; then OPENCV=debian; else OPENCV=pypi; fi
fi

# Debian's cv2 is built for Debian's own interpreter.
[ -n "$PYTHON" ] || { [ "$OPENCV" = debian ] && PYTHON=/usr/bin/python3 || PYTHON=python3; }

if [ "$OPENCV" = debian ]; then
  [ "$(id -u)" = 0 ] || die "the Debian route installs python3-opencv with apt-get: run as root (sudo)"
  echo "install.sh: Debian's python3-numpy and python3-opencv ($(dpkg --print-architecture))"
  PACKAGES="python3 python3-venv python3-numpy python3-opencv"
  # shellcheck disable=SC2086
  dpkg -s $PACKAGES >/dev/null 2>&1 || { apt-get update -q && \
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $PACKAGES; }
fi

"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || die \
  "$("$PYTHON" -c 'import platform; print("Python", platform.python_version())') is older than 3.11:" \
  "on BlueOS use the extension (README, 'BlueOS extension'); on a Raspberry Pi use Raspberry Pi OS bookworm"

echo "install.sh: venv in $PREFIX/venv"
if [ "$OPENCV" = debian ]; then
  "$PYTHON" -m venv --system-site-packages "$PREFIX/venv"
  "$PREFIX/venv/bin/pip" install -q --disable-pip-version-check "$SRC"
else
  "$PYTHON" -m venv "$PREFIX/venv"
  "$PREFIX/venv/bin/pip" install -q --disable-pip-version-check "$SRC[opencv]"
fi
"$PREFIX/venv/bin/python" -c 'import cv2, numpy, pymavlink, aiohttp
print("install.sh: numpy", numpy.__version__, "OpenCV", cv2.__version__, "from", cv2.__file__)'
"$PREFIX/venv/bin/companion" check-config "$SRC/config/companion.toml" >/dev/null
echo "install.sh: $PREFIX/venv/bin/companion works ($(du -sh "$PREFIX/venv" | cut -f1) in the venv)"

if [ "$SYSTEMD" = 1 ]; then
  [ "$(id -u)" = 0 ] || die "--systemd needs root"
  id companion >/dev/null 2>&1 || \
    useradd --system --groups dialout,video --home-dir /var/lib/companion companion
  if [ -e /etc/companion/companion.toml ]; then
    echo "install.sh: /etc/companion/companion.toml kept as it is"
  else
    install -D -m 0644 "$SRC/config/companion.toml" /etc/companion/companion.toml
  fi
  install -m 0644 "$SRC/systemd/companion.service" /etc/systemd/system/companion.service
  if [ "$PREFIX" != /opt/companion ]; then
    sed -i "s|/opt/companion/venv|$PREFIX/venv|" /etc/systemd/system/companion.service
  fi
  # Booted with systemd: reload it; in a chroot or an image being built, enable works offline.
  [ -d /run/systemd/system ] && systemctl daemon-reload
  systemctl enable companion.service
  echo "install.sh: edit /etc/companion/companion.toml, then: sudo systemctl start companion"
fi
