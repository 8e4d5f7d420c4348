"""Crash-safe files and folders: what every writer of user data in facejax goes through.

A folder is published by building it under a hidden temporary sibling and moving it into place:

- onto a free name with one ``rename`` (atomic);
- onto an existing folder with Linux's ``renameat2(RENAME_EXCHANGE)``, which swaps the two in one
  atomic step, so the path holds the old folder or the new one at every instant; the old one,
  now under the temporary name, is then deleted;
- where the filesystem cannot exchange, with two renames (the old folder aside to ``.NAME.old-*``,
  the new one in). A crash between them leaves no folder at the path; :func:`recover` (which every
  reader and writer here calls first) moves the old one back.

Temporary names carry the writer's host and process id (``.NAME.tmp-HOST-PID-RAND``), so a later
:func:`recover` deletes the leftovers of writers that died on this host and never touches one
that is still running, nor one of another host sharing the filesystem.
"""

from __future__ import annotations

import ctypes
import errno
import os
import re
import shutil
import socket
import uuid
from pathlib import Path

__all__ = ["fsync_dir", "write_file", "temp_sibling", "publish_dir", "recover", "leftovers"]

_HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:32] or "host"
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2
_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)-[0-9a-f]+$")


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _tag(kind: str) -> str:
    return f"{kind}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def temp_sibling(final: Path, kind: str = "tmp") -> Path:
    """A fresh hidden name beside ``final`` (not created): ``.NAME.KIND-HOST-PID-RAND``."""
    final = Path(final)
    return final.parent / f".{final.name}.{_tag(kind)}"


def write_file(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a synced temporary sibling renamed over it, then the
    folder synced. A reader sees the old content or the new, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


_libc = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically; False where the kernel or filesystem cannot."""
    global _libc
    if os.environ.get("FACEJAX_NO_RENAME_EXCHANGE"):      # exercises the two-rename path in tests
        return False
    try:
        _libc = _libc or ctypes.CDLL(None, use_errno=True)
        fn = _libc.renameat2
    except (OSError, AttributeError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def publish_dir(tmp: Path, final: Path) -> None:
    """Move the complete folder ``tmp`` onto ``final`` (a free name or an existing folder the caller
    has checked is safe to replace) as described in the module docstring."""
    tmp, final = Path(tmp), Path(final)
    fsync_dir(tmp)
    if not final.exists():
        os.rename(tmp, final)
    elif _exchange(tmp, final):
        shutil.rmtree(tmp)                                  # tmp now holds the old folder
    else:
        old = temp_sibling(final, "old")
        os.rename(final, old)
        try:
            os.rename(tmp, final)
        except BaseException:
            os.rename(old, final)                           # put the old folder back
            raise
        fsync_dir(final.parent)
        shutil.rmtree(old)
    fsync_dir(final.parent)


def _alive(host: str, pid: int) -> bool:
    if host != _HOST:
        return True                       # another machine's writer: we cannot tell, leave it
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def leftovers(final: Path) -> list[Path]:
    """Hidden ``.tmp-*`` / ``.old-*`` siblings that writers of ``final`` left behind."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    out = []
    for p in final.parent.iterdir():
        m = _LEFTOVER.match(p.name)
        if m and m["name"] == final.name:
            out.append(p)
    return sorted(out)


def recover(final: Path) -> None:
    """Repair what a crashed writer of ``final`` left: put an ``.old-*`` folder back when ``final``
    is missing (a crash between the two renames), and delete leftovers of dead writers."""
    final = Path(final)
    stale = []
    for p in leftovers(final):
        m = _LEFTOVER.match(p.name)
        if not _alive(m["host"], int(m["pid"])):
            stale.append((m["kind"], p))
    if not final.exists():
        olds = [p for kind, p in stale if kind == "old"]
        if olds:
            os.rename(olds[-1], final)
            fsync_dir(final.parent)
    for _, p in stale:
        if p.exists():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
