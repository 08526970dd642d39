"""Output folders: checked before any work, written so that nothing half-written is left.

``check_out_dir`` is the one check of ``ctgym run``, ``ctgym benchmark``, ``ctgym train`` and
``ctgym dataset build`` (and of an env's ``measurement_store``): a command that runs for minutes
or hours fails at once, with one line naming the path, rather than with a traceback at its first
write. What an existing folder may be (a run to replace, a run to resume, a data set to fill)
each command decides itself. ``write_atomic`` writes one file through a temporary sibling and a
rename, with the mode the umask gives.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from ctgym.errors import ConfigError

__all__ = ["check_out_dir", "write_atomic"]


def check_out_dir(path, *, what: str = "--out", beside: bool = False) -> Path:
    """``path`` as a ``Path`` once it is known that an output folder can be written there.

    ``path`` must be non-empty and a folder or absent, and this process must be able to create
    folders where the output is written: in ``path`` itself where it exists, else in its nearest
    existing ancestor; with ``beside`` (the output is written to a sibling and renamed, or an
    existing folder replaced) also in the nearest existing ancestor of its parent. A real probe
    (a folder made and removed) catches permissions, read-only mounts and ``/proc`` or ``/sys``
    alike, and leaves nothing behind. ``what`` names the path in messages.

    Raises:
        ConfigError: an empty path, a path that is a file or lies under one, or a folder in
            which nothing can be created.
    """
    if not str(path).strip():
        example = f", e.g. {what} runs/NAME" if what.startswith("--") else ""
        raise ConfigError(f"{what} is empty; name a folder{example}")
    path = Path(path)
    if (path.exists() or path.is_symlink()) and not path.is_dir():
        raise ConfigError(f"{what} {str(path)!r} exists and is not a folder")
    targets = {_nearest_existing(path.absolute())}
    if beside:
        targets.add(_nearest_existing(path.absolute().parent))
    for existing in sorted(targets):
        if not existing.is_dir():
            raise ConfigError(f"{what} {str(path)!r} lies under {str(existing)!r}, which is a file, not a folder")
        try:
            probe = existing / f".ctgym-probe.{secrets.token_hex(4)}"
            probe.mkdir()
            probe.rmdir()
        except OSError as exc:
            raise ConfigError(
                f"{what} {str(path)!r}: cannot create folders in {str(existing)!r} ({exc.strerror or exc})"
            ) from None
    return path


def _nearest_existing(path: Path) -> Path:
    while not path.exists():
        path = path.parent
    return path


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
