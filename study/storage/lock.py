"""The OS lock that gives one server process its database file, and the file's identity
(how the writer notices the file was removed or replaced under it)."""
from __future__ import annotations

import os
from pathlib import Path

from study.storage.errors import DatabaseInUse

__all__ = ["DatabaseLock", "lock_database", "file_identity"]


class DatabaseLock:
    """Exclusive OS locks on ``<db>.lock`` and on the database file itself, held while this
    object lives (the kernel drops them when the process dies, kill -9 included, so a crash
    never blocks the restart)."""

    def __init__(self, fd: int, path: Path, db_fd: int | None = None):
        self.fd, self.path, self.db_fd = fd, path, db_fd

    def release(self) -> None:
        for name in ("db_fd", "fd"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)


def _flock_holder(fd: int) -> str:
    """The pid holding a flock on the file open at ``fd`` (from ``/proc/locks``), or "?"."""
    s_ = os.fstat(fd)
    want = f"{os.major(s_.st_dev):02x}:{os.minor(s_.st_dev):02x}:{s_.st_ino}"
    try:
        with open("/proc/locks") as f:
            for line in f:
                parts = line.split()
                if len(parts) > 5 and parts[1] == "FLOCK" and parts[5] == want:
                    return parts[4]
    except OSError:
        pass
    return "?"


def lock_database(path: str) -> DatabaseLock:
    """Take the database for this process, or raise :class:`DatabaseInUse` naming the pid
    of the process that has it.

    The lock follows the file, not the name it was given (issue 22 §7): the lock file sits
    beside the database's resolved path (a symlink leads to the same one), and the database
    file itself is locked too, so a hard link (another name for the same inode, with its
    own WAL: a second server there would corrupt the study) is refused as well. flock is
    independent of the POSIX locks SQLite takes on the same file; this fd stays open until
    the server ends, so its close cannot drop SQLite's locks under it.
    """
    import fcntl
    db = Path(path).resolve()
    db.parent.mkdir(parents=True, exist_ok=True)
    lock = db.with_name(db.name + ".lock")
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise DatabaseInUse(f"database {path} is in use by another lisc server "
                            f"(pid {pid})") from None
    try:
        db_fd = os.open(db, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        os.close(fd)
        raise
    try:
        fcntl.flock(db_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _flock_holder(db_fd)
        os.close(db_fd)
        os.close(fd)
        raise DatabaseInUse(f"database {path} is in use by another lisc server under "
                            f"another name of the same file (pid {pid})") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return DatabaseLock(fd, lock, db_fd)


def file_identity(path: str):
    """``(device, inode)`` of the file at ``path``, or None if there is none."""
    try:
        st_ = os.stat(path)
    except OSError:
        return None
    return (st_.st_dev, st_.st_ino)
