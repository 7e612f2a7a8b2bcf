"""One process per run directory: an advisory ``flock`` on ``RUN/.run.lock``, held while a run trains, resumes or
serves its labeling sessions (``sb3-sequel label``).

The kernel drops the lock when its holder ends, however it ends (a forked background worker holds a copy of the
descriptor, and dies with its parent: :func:`sb3_sequel.schedule.die_with_parent`). The file holds the pid of the
last holder: a second process is refused at once with that pid, before it asks any query; a lock file left by a
process that no longer runs is taken over with a message. Inside one process the lock is shared: a second callback
(a ``learn()`` after a failed one, a resume in a test) takes the one the process holds.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import threading
import warnings

LOCK_NAME = ".run.lock"


class RunDirectoryLocked(RuntimeError):
    """Another process holds the run directory."""


#: the locks this process holds: real path of the folder → (descriptor, holders)
_held: dict[str, list[int]] = {}
_guard = threading.Lock()


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user's
        return True
    return True


def _holder(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def acquire(folder: str | os.PathLike, what: str = "this run") -> str:
    """Take the lock of run directory ``folder`` (created if missing) for this process; returns the folder's real path
    (the key :func:`release` takes).

    :param what: who takes it, for the message of a process that is refused ("the resume", "sb3-sequel label")
    :raises RunDirectoryLocked: when another process holds it (the message names its pid)
    :raises ValueError: when the lock file is a symbolic link (it would lock, and write, a file outside the run)
    """
    os.makedirs(folder, exist_ok=True)
    key = os.path.realpath(folder)
    with _guard:
        if key in _held:
            _held[key][1] += 1
            return key
        path = os.path.join(key, LOCK_NAME)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ValueError(f"{path} is a symbolic link; remove it (a run's lock file must be its own)") from None
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = _holder(fd)
            os.close(fd)
            holder = f"pid {pid}" if pid is not None else "a process whose pid it did not write"
            raise RunDirectoryLocked(
                f"{key} is in use by another sb3-sequel process ({holder}); {what} cannot use it at the same time: "
                "wait for that process to end, or stop it"
            ) from None
        previous = _holder(fd)
        if previous is not None and previous != os.getpid() and not _pid_running(previous):
            warnings.warn(f"took over the lock of {key} left by pid {previous}, which no longer runs", stacklevel=2)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _held[key] = [fd, 1]
        return key


def release(key: str) -> None:
    """Give back one hold of the lock :func:`acquire` returned ``key`` for (the last one unlocks the folder)."""
    with _guard:
        entry = _held.get(key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            del _held[key]
            with contextlib.suppress(OSError):
                os.ftruncate(entry[0], 0)  # a pid left in the file says its holder was killed
            fcntl.flock(entry[0], fcntl.LOCK_UN)
            os.close(entry[0])


def held(folder: str | os.PathLike) -> bool:
    """Whether this process holds the lock of ``folder``."""
    return os.path.realpath(folder) in _held
