"""The BlueOS extension's configuration on its bind mount (docs/blueos.md).

    python first_start.py /data/companion.toml

When the file does not exist (the extension's first start) it is written from the defaults
(every key, with its comment, as `companion default-config` prints them) with:

- ``[service] mavlink = "udpin:127.0.0.1:14770"``: the companion listens where the BlueOS
  "Autopilot Endpoints" entry the user adds (UDP Client, 127.0.0.1:14770) sends;
- ``[service] tlog`` in ``tlogs/`` beside the file; ``[web] state_dir`` the file's folder;
- ``[web] listen = "0.0.0.0:9271"`` (BlueOS's helper lists only pages on all interfaces)
  and, as the service requires off loopback, a random ``[web] token``, made once here and
  kept in the file.

``COMPANION_SOURCE``, ``COMPANION_MAVLINK`` and ``COMPANION_WEB_LISTEN`` in the environment
replace those values in the file written at the first start (BlueOS: the extension's
"Env"); they are not read again. An existing file is never changed: a page's "save" or the
user's editor owns it. Every start prints where the page is and its token, for the
container's log.
"""

from __future__ import annotations

import os
import secrets
import sys
from pathlib import Path

from companion.config import ConfigError, dump_toml, load_config
from companion.web.params import is_loopback, parse_listen

DEFAULT_LISTEN = "0.0.0.0:9271"
DEFAULT_MAVLINK = "udpin:127.0.0.1:14770"
DEFAULT_SOURCE = "synthetic"
HEADER = """\
# ROV vision companion, BlueOS extension: written at the extension's first start
# (deploy/blueos/first_start.py); on the vehicle this file is
# /usr/blueos/extensions/rov-companion/companion.toml. Edit it, or save from the page,
# then restart the extension. [web] token is the page's secret for any change.

"""


def first_config(data: Path, env: dict[str, str]) -> str:
    config = load_config(None)
    config = config.replace(
        "service",
        source=env.get("COMPANION_SOURCE", DEFAULT_SOURCE),
        mavlink=env.get("COMPANION_MAVLINK", DEFAULT_MAVLINK),
        tlog=str(data / "tlogs" / "companion.tlog"),
    )
    config = config.replace(
        "web",
        listen=env.get("COMPANION_WEB_LISTEN", DEFAULT_LISTEN),
        token=secrets.token_urlsafe(18),
        state_dir=str(data),
    )
    return HEADER + dump_toml(config)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: first_start.py CONFIG.toml", file=sys.stderr)
        return 2
    path = Path(argv[1])
    if not path.exists():
        try:
            text = first_config(path.parent.resolve(), dict(os.environ))
        except ConfigError as e:  # a bad COMPANION_* value
            print(f"rov-companion: not written, {e}", file=sys.stderr)
            return 2
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        print(f"rov-companion: first start, wrote {path}", flush=True)
    try:
        config = load_config(path)
    except ConfigError as e:  # `companion run` says it too, and stops with exit code 2
        print(f"rov-companion: {e}", file=sys.stderr, flush=True)
        return 0
    web = config.web
    if web.listen:
        host, port = parse_listen(web.listen)
        any_host = host in ("0.0.0.0", "::")
        where = "VEHICLE" if any_host else (f"[{host}]" if ":" in host else host)
        token = f", token {web.token}" if web.token else ""
        print(f"rov-companion: commissioning page http://{where}:{port}/{token}"
              f"{f' (e.g. http://192.168.2.2:{port}/)' if any_host else ''}"
              f"{' (loopback only)' if is_loopback(host) else ''}", flush=True)
    print(f"rov-companion: MAVLink {config.service.mavlink}, source {config.service.source}, "
          f"tlog {config.service.tlog or 'none'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
