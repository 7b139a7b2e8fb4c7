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
