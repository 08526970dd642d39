"""Output folders: checked before any work, written so that nothing half-written is left.

``check_out_dir`` is the one check every command that writes a folder makes before it starts
(``ctgym run`` on the folder's parent, since it writes a sibling and renames it; ``ctgym
benchmark`` on the folder itself, which it fills in place). ``write_atomic`` writes one file
through a temporary sibling and a rename, with the mode the umask gives.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from ctgym.errors import ConfigError

__all__ = ["check_out_dir", "write_atomic"]


def check_out_dir(out_dir, *, flag: str = "--out", beside: bool = False) -> Path:
    """``out_dir`` as a ``Path`` once it is known that the folder is, or can be made, and written.

    A real probe (a folder made and removed) finds missing permissions, read-only mounts and
    pseudo-filesystems (``/proc``, ``/sys``) alike. An existing ``out_dir`` must be a folder;
    the probe runs in it, or in its nearest existing ancestor when it is not there yet.

    Args:
        out_dir: the output folder.
        flag: how the messages name it (the command's option).
        beside: the writer creates a sibling of ``out_dir`` and renames it (``ctgym run``):
            probe its parent instead, and let an existing ``out_dir`` be anything (the caller
            decides whether it may be replaced).

    Raises:
        ConfigError: an empty path; an existing ``out_dir`` that is not a folder; a path under a
            file; a place where no folder can be created.
    """
    if not str(out_dir).strip():
        raise ConfigError(f"{flag} is empty; name the output folder")
    out_dir = Path(out_dir)
    if not beside and (out_dir.exists() or out_dir.is_symlink()) and not out_dir.is_dir():
        raise ConfigError(f"{flag} {str(out_dir)!r} exists and is not a folder")
    existing = out_dir.absolute().parent if beside else out_dir.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{flag} {str(out_dir)!r} lies under {str(existing)!r}, which is a file, not a folder")
    try:
        probe = existing / f".ctgym-probe.{secrets.token_hex(4)}"
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        raise ConfigError(
            f"{flag} {str(out_dir)!r}: cannot create folders in {str(existing)!r} ({exc.strerror or exc})"
        ) from None
    return out_dir


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and a rename (folders made as
    needed). The file gets the mode the umask gives (``0o666 & ~umask``), as ``open`` would."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, as with open()
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
