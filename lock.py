"""One run per folder: the LOCK file in a run's folder, locked by the kernel while the run lives.

``runs.claim`` takes it before a run writes anything and releases it however the run ends. The lock is
``flock``'s, not the process id inside the file (that is only for the messages): it ends with its process,
by kill -9 too, so a killed run's LOCK is taken over, and of two runs that find one such LOCK only one gets it.
The env workers a run forks (Atari) do not keep it: the lock ends with the run, not with a worker that hangs.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
import time

from envs import InputError

HELD: set[int] = set()  # the open LOCK files of this process's runs


def take(lock_path: str) -> int | None:
    """Lock ``lock_path`` (made if missing) and write this process's id into it. -> the open file, held for the
    run, or None when a live process holds it. InputError when it is not a plain file (a link would make the run
    write into the file it points to); OSError when the folder cannot be written.

    A file that its holder removed as this one opened it is not the one in its place, which is locked instead;
    a stale LOCK this process may not write (another user's) is replaced; an ``is_locked`` probe is waited out.
    """
    for attempt in range(10):
        if os.path.lexists(lock_path) and not is_plain_file(os.lstat(lock_path)):
            raise InputError(f"{lock_path} is not a run's LOCK (a link, a folder?): remove it, then run again")
        try:
            fd, writable = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644), True
        except PermissionError:  # read-only: locked to test it, and replaced if stale
            fd, writable = os.open(lock_path, os.O_RDONLY | os.O_NOFOLLOW), False
        try:
            with contextlib.suppress(BlockingIOError, FileNotFoundError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                if os.path.samestat(os.fstat(fd), os.stat(lock_path)) and is_plain_file(os.fstat(fd)):
                    if writable:
                        os.ftruncate(fd, 0)
                        os.write(fd, f"{os.getpid()}\n".encode())
                        HELD.add(fd)
                        return fd
                    os.remove(lock_path)  # stale, and the next pass makes this process's own
        finally:
            if fd not in HELD:
                os.close(fd)
        time.sleep(0.01 * attempt)
    return None


def release(fd: int, lock_path: str) -> None:
    """Remove the LOCK if it is still the file ``fd`` locked (not one made since in its place), then unlock it."""
    with contextlib.suppress(OSError):  # a folder made read-only mid-run: its own error is the one shown
        if os.path.samestat(os.fstat(fd), os.stat(lock_path)):
            os.remove(lock_path)  # while locked: whoever locks the file next finds it gone (take)
    HELD.discard(fd)
    os.close(fd)


def is_plain_file(st: os.stat_result) -> bool:
    return stat.S_ISREG(st.st_mode) and st.st_nlink == 1


def is_locked(lock_path: str) -> bool:
    """Whether a live run holds ``lock_path`` (a killed run's LOCK is not held): a shared lock, tried for a moment."""
    try:
        fd = os.open(lock_path, os.O_RDONLY | os.O_NONBLOCK)  # O_NONBLOCK: a FIFO named LOCK does not hang
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # granted when no run holds it; closing the file drops it
        return False
    except BlockingIOError:
        return True
    except OSError:  # not a file that takes a lock
        return False
    finally:
        os.close(fd)


def read_pid(lock_path: str) -> int | None:
    """The process id a run wrote into its LOCK file, or None (no file, or nothing written yet)."""
    with contextlib.suppress(OSError, ValueError):
        with open(lock_path) as f:
            return int(f.read().strip())
    return None


def close_in_child() -> None:
    """After a fork (an env worker): close the copies of the held LOCK files, so that the lock ends with the run."""
    for fd in HELD:
        with contextlib.suppress(OSError):
            os.close(fd)
    HELD.clear()


os.register_at_fork(after_in_child=close_in_child)
