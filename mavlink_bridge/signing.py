"""MAVLink 2 message signing: the key file and the policy for unsigned messages.

Key file formats (first match wins):
- exactly 32 bytes: the raw secret key;
- 64 hexadecimal digits (surrounding whitespace ignored): the key in hex;
- anything else: a passphrase, its first line; the key is SHA-256 of it in UTF-8, as
  MAVProxy's ``signing setup PASSPHRASE`` derives it.
The file must not be accessible by group or others (mode & 0o077 == 0).
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import stat
from pathlib import Path

from mavlink_bridge.config import MavlinkConfigError

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret key from ``path``; :class:`MavlinkConfigError` naming it if unusable."""
    path = Path(path)
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
        data = path.read_bytes()
    except OSError as e:
        raise MavlinkConfigError(f"signing key file {path}: {e.strerror or e}") from e
    if mode & 0o077:
        raise MavlinkConfigError(
            f"signing key file {path} has mode {mode:04o}: it must not be accessible by group "
            f"or others (chmod 600 {path})"
        )
    if len(data) == 32:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError as e:
        raise MavlinkConfigError(
            f"signing key file {path}: neither 32 raw bytes, 64 hex digits nor a passphrase"
        ) from e
    if _HEX_KEY.fullmatch(text):
        return bytes.fromhex(text)
    passphrase = text.splitlines()[0].strip() if text else ""
    if not passphrase:
        raise MavlinkConfigError(f"signing key file {path} is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def reject_unsigned(_mav: object, _msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback: with signing on, accept no unsigned message."""
    return False


def new_key_file(path: str | Path) -> bytes:
    """The key in ``path`` if the file exists (:func:`load_signing_key`), else a new random
    32-byte key written there as 64 hex digits, mode 0600 from its creation."""
    path = Path(path)
    if path.exists():
        return load_signing_key(path)
    key = secrets.token_bytes(32)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key.hex() + "\n")
    except OSError as e:
        raise MavlinkConfigError(f"signing key file {path}: {e.strerror or e}") from e
    return key


def set_key_in_config(config: str | Path, key_path: str | Path) -> None:
    """Point ``[mavlink] signing_key_file`` of the TOML file ``config`` at ``key_path``,
    editing the text in place (comments kept); the section is added if missing."""
    config = Path(config)
    text = config.read_text() if config.exists() else ""
    line = f'signing_key_file = "{Path(key_path).resolve()}"'
    out, section, done = [], None, False
    for row in text.splitlines():
        stripped = row.strip()
        if stripped.startswith("[") and stripped.endswith("]"):
            if section == "mavlink" and not done:
                out.append(line)
                done = True
            section = stripped[1:-1].strip()
        elif section == "mavlink" and re.match(r"signing_key_file\s*=", stripped):
            row, done = line, True
        out.append(row)
    if not done:
        out += [line] if section == "mavlink" else ["", "[mavlink]", line]
    config.write_text("\n".join(out) + "\n")
