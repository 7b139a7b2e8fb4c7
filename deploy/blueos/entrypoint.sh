#!/bin/sh
# The BlueOS extension's command (deploy/blueos/Dockerfile, docs/blueos.md): the
# configuration, tlogs and recordings live on the bind mount /data (on the vehicle
# /usr/blueos/extensions/rov-companion). The first start writes /data/companion.toml
# (first_start.py: the BlueOS MAVLink endpoint, the page on all interfaces at port 9271
# with a random [web] token); every start prints the page's address and token. Then
# `companion run` replaces this shell as the container's process 1, as the unprivileged
# user companion (uid 1000, group video) with no capabilities, so that `docker stop`'s
# SIGTERM reaches it and it closes the tlog within 2 s.
set -eu
DATA=${COMPANION_DATA:-/data}
VENV=/opt/companion/venv
HERE=$(dirname "$0")

mkdir -p "$DATA"
if [ "$(id -u)" = 0 ]; then
  # The page's "save" writes companion.toml.tmp and renames it, keeping companion.toml.bak.
  chown companion:companion "$DATA"
  find "$DATA" -maxdepth 1 -name 'companion.toml*' -exec chown companion:companion {} +
  # Folders made or filled as root (BlueOS's terminal, File Browser) become the service's.
  for dir in tlogs recordings; do
    [ ! -d "$DATA/$dir" ] || chown -R companion:companion "$DATA/$dir"
  done
  RUN_AS="setpriv --reuid=companion --regid=companion --init-groups --no-new-privs
          --inh-caps=-all --bounding-set=-all"
else
  RUN_AS=
fi
$RUN_AS "$VENV/bin/python" "$HERE/first_start.py" "$DATA/companion.toml"
# shellcheck disable=SC2086  # RUN_AS is words
exec $RUN_AS "$VENV/bin/companion" run --config "$DATA/companion.toml" "$@"
