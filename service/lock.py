"""One server per data dir: an exclusive ``flock`` on ``DATA_DIR/server.lock``, taken before
the server touches anything there (its start-up recovery would otherwise fail the other
server's running jobs and remove their files) and held until the process ends."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from service.errors import StartError

LOCK_NAME = "server.lock"
_held: dict[Path, int] = {}  # data dir → descriptor holding its lock (one per process)


def lock_data_dir(data_dir: Path) -> None:
    """Take the data dir's lock, or raise StartError when another process holds it. Taking it
    again in the same process is a no-op (``serve()`` checks it before the app starts)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    key = data_dir.resolve()
    if key in _held:
        return
    fd = os.open(key / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 32).decode("ascii", "replace").strip()
        os.close(fd)
        pid = f" (pid {holder})" if holder.isdigit() else ""
        raise StartError(
            f"the data dir is in use by another server{pid}: stop that one, or give this one "
            "its own PCSNET_DATA_DIR"
        ) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _held[key] = fd
