"""Files the page may hand out: only regular files inside the state directory."""

from __future__ import annotations

from pathlib import Path


class FileRefused(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def confined(root: Path, name: str) -> Path:
    """``name`` (relative to ``root``, or absolute) resolved, if it lies inside ``root``.

    Symbolic links and ``..`` are resolved first, so neither leads out of ``root``.

    Raises
    ------
    FileRefused
        403 outside the state directory, 404 when no such regular file exists.
    """
    base = root.resolve()
    path = (base / name).resolve()
    if not path.is_relative_to(base):
        raise FileRefused(403, f"refused: {name} is outside the state directory {root}")
    if not path.is_file():
        raise FileRefused(404, f"no file {name} in the state directory {root}")
    return path
