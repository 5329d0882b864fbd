"""One run per folder, and one per checkpoint: the claim a run takes before it writes anything (``claim``).

A run's folder holds a LOCK file, locked by the kernel while the run lives; a checkpoint outside the folder (an
outside ``--save``) has one beside it, ``<checkpoint>.lock``. ``claim`` takes them, with every check that can
refuse the run, before anything is written or removed, and releases them however the run ends. The lock is
``flock``'s, not the process id inside the file (that is only for the messages): it ends with its process,
by kill -9 too, so a killed run's LOCK is taken over, and of two runs that find one such LOCK only one gets it.
The env workers a run forks (Atari) do not keep it: the lock ends with the run, not with a worker that hangs.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import stat
import time

import cli
import runs
from envs import InputError

HELD: dict[int, str] = {}  # the open LOCK files of this process's runs: their paths


@contextlib.contextmanager
def claim(config):
    """Hold ``config.logdir`` for this run: its LOCK file (and ``<checkpoint>.lock`` beside a --save outside it),
    locked while the run lives, released however it ends.

    Checks, before anything is written or removed, that the folder can be written (making it is the
    test), that no live run uses it or the checkpoint (the lock of a killed process is taken over), that the
    checkpoint's folder can be written, and that it holds no earlier run unless --resume or --overwrite.
    Raises InputError saying what to do; folders it made are removed again if the run never starts.
    """
    made, lock_path = missing_folders(config.logdir), os.path.join(config.logdir, "LOCK")
    save_lock, others = f"{config.save}.lock", set(HELD)  # others: the locks of other runs in this process
    if os.path.lexists(os.path.normpath(config.logdir)) and not os.path.isdir(config.logdir):
        raise InputError(f"--logdir {config.logdir} is a file, not a folder: choose another --logdir")
    try:
        try:
            os.makedirs(config.logdir, exist_ok=True)
            hold(lock_path, config.logdir)
        except OSError as e:
            raise InputError(f"cannot write the run folder {config.logdir}: {e.strerror}") from None
        check_save_name(config, lock_path)
        outside = not runs.in_run_folder(config.save, config)
        if outside:  # taken before check_save_owner: of two runs that race for one checkpoint, one sees the other
            try:
                hold(save_lock, f"--save {config.save}")
            except OSError as e:
                raise InputError(f"--save {config.save}: cannot make its lock {save_lock} ({e.strerror})") from None
        elif is_locked(save_lock):
            raise in_use(f"--save {config.save}", save_lock)
        check_save_owner(config, outside)
        check_outputs(config)
        yield
    finally:  # the locks this claim took, read from HELD: a Ctrl-C just after take() recorded one cannot keep it
        mine = [(fd, path) for fd, path in HELD.items() if fd not in others and path in (lock_path, save_lock)]
        for fd, path in reversed(mine):  # the last taken first; not another thread's claim of other paths
            release(fd, path)
        for folder in made:  # deepest first: the folders this claim made, if nothing was written into them
            with contextlib.suppress(OSError):
                os.rmdir(folder)


def hold(lock_path: str, what: str) -> None:
    """Take the lock ``lock_path`` of ``what`` (a folder or a checkpoint) into ``HELD``; InputError if a live run
    holds it."""
    if take(lock_path) is None:
        raise in_use(what, lock_path)


def in_use(what: str, lock_path: str) -> InputError:
    holder = f"process {pid}" if (pid := read_pid(lock_path)) else "another process"
    return InputError(f"{what} is in use by {holder}, a run: let it finish or stop it")


def missing_folders(path: str) -> list[str]:
    """The folders that ``os.makedirs(path)`` would create, deepest first."""
    missing = []
    while path and not os.path.exists(path):
        missing.append(path)
        path = os.path.dirname(path)
    return missing


def check_save_name(config, lock_path: str) -> None:
    """InputError unless --save names a writable file that is not one of the run's own files nor a lock's name."""
    runs.check_writable(config.save, "--save", runs.temporary(config.save))  # write_atomic's name
    own = [os.path.join(config.logdir, f) for f in (*runs.OUTPUTS, *runs.DERIVED)] + [lock_path]
    if any(os.path.realpath(config.save) == os.path.realpath(p) for p in own) or config.save.endswith(".lock"):
        raise InputError(
            f"--save {config.save} is one of the run's own files or a lock's: name another, e.g. model.npz"
        )


def check_save_owner(config, outside: bool) -> None:
    """InputError when --save is the checkpoint of a run in another folder (which --overwrite would delete), or
    outside the run's folder, in another run's."""
    folder, owner = os.path.dirname(os.path.abspath(config.save)), None
    if outside and (os.path.isfile(os.path.join(folder, "config.json")) or is_locked(os.path.join(folder, "LOCK"))):
        if not (config.resume and writes_to(config.save, config.logdir)):  # a run made there since: this one goes on
            raise InputError(f"--save {config.save} is in the folder of another run: choose a file outside it")
    if os.path.isfile(config.save) and not config.resume:  # a resume compares the settings (load_checkpoint)
        owner = checkpoint_folder(config.save)  # None: not a checkpoint, --overwrite may replace it
    # In the run's folder a checkpoint is its own, wherever the folder has moved, but for another run's --save
    if owner and os.path.realpath(owner) != os.path.realpath(config.logdir) and (outside or saves_to(owner, config)):
        other = "--save" if outside else "--logdir"  # inside: the folder's default checkpoint, most likely
        raise InputError(f"--save {config.save} is the checkpoint of the run in {owner}: choose another {other}")


def checkpoint_folder(path: str) -> str | None:
    """The run folder that wrote the checkpoint at ``path`` (by its stored config), or None: not an A2CER one."""
    try:
        return runs.checkpoint_owner(runs.read_checkpoint_config(path))
    except (InputError, KeyError, TypeError):  # KeyError, TypeError: a stored config without a logdir
        return None


def writes_to(checkpoint: str, logdir: str) -> bool:
    """Whether ``checkpoint`` is the checkpoint of the run in ``logdir``: the folder its config names is ``logdir``,
    or is gone (the folder moved; a copy's original is still there, and ``load_checkpoint`` compares the settings)."""
    owner = checkpoint_folder(checkpoint)
    return owner is not None and (os.path.realpath(owner) == os.path.realpath(logdir) or not os.path.isdir(owner))


def stored_checkpoint(logdir: str) -> str | None:
    """The checkpoint of the run in ``logdir`` as its config.json names it, or None (no run's config.json there)."""
    try:
        return runs.stored_settings(logdir, {})["save"]
    except InputError:
        return None


def saves_to(logdir: str, config) -> bool:
    """Whether the run in ``logdir`` (if one is there) writes its checkpoint to ``config.save``."""
    checkpoint = stored_checkpoint(logdir)
    return checkpoint is not None and os.path.realpath(checkpoint) == os.path.realpath(config.save)


def check_outputs(config) -> None:
    """Refuse a folder that holds an earlier run, unless --resume (which needs its checkpoint) or --overwrite, and a
    folder where the run writes a file (found before --overwrite removes the other files, or a resume trains)."""
    derived = [os.path.join(config.logdir, f) for f in runs.DERIVED if config.overwrite]  # removed too, last
    if folders := [p for p in [*runs.output_paths(config), *derived] if os.path.isdir(p)]:
        raise InputError(f"{folders[0]} is a folder, where the run writes a file: move it away")
    if config.resume:
        if not os.path.isfile(config.save):
            raise InputError(f"cannot resume {config.logdir}: no checkpoint {config.save} (moved away, or the run "
                             "stopped before its first): put it back, or its command with --overwrite starts "
                             "afresh")  # fmt: skip
        return
    existing = [p for p in runs.output_paths(config) if os.path.exists(p)]
    if set(existing) - {config.save} and not is_run_config(os.path.join(config.logdir, "config.json")):
        names = ", ".join(os.path.basename(p) for p in existing if p != config.save)  # a run writes config.json first
        raise InputError(f"{config.logdir} holds files of the names a run writes ({names}) but no run's config.json: "
                         "move them away or choose another --logdir")  # fmt: skip
    if existing == [config.save] and not config.overwrite:  # an empty folder, but a file where the checkpoint goes
        raise InputError(f"--save {config.save} exists already: --overwrite replaces it, or choose another --save")
    if existing and not config.overwrite:
        checkpoint = stored_checkpoint(config.logdir) or config.save  # the run's, whatever this --save is
        if not os.path.isfile(checkpoint):  # --resume would be refused
            raise InputError(f"{config.logdir} holds a run without its checkpoint {checkpoint} (moved away, or the run "
                             "stopped before its first): put it back to --resume, --overwrite starts afresh, or choose "
                             "another --logdir")  # fmt: skip
        raise InputError(
            f"{config.logdir} already holds a run: pass --resume {cli.typed_path(config.logdir)} to continue it, "
            "--overwrite to replace it, or choose another --logdir"
        )


def is_run_config(path: str) -> bool:
    """Whether ``path`` is a run's config.json (a JSON object with its ``config`` block), not another file so named."""
    try:
        with open(path) as f:
            return isinstance(json.load(f).get("config"), dict)
    except (OSError, ValueError, AttributeError):
        return False


def take(lock_path: str) -> int | None:
    """Lock ``lock_path`` (made if missing) and write this process's id into it. -> the open file, held for the
    run, or None when a live process holds it. InputError when it is not a run's LOCK (a link would make the run
    write into the file it points to), when it is another user's and unreadable, or when its file system has no
    locks; OSError when the folder cannot be written.

    A file that its holder removed as this one looked at it is not the one in its place, which is locked instead;
    a stale LOCK this process may not write (another user's) is replaced; an ``is_locked`` probe is waited out.
    """
    for attempt in range(10):
        time.sleep(0.01 * attempt)
        with contextlib.suppress(FileNotFoundError):  # none there (or just removed): made below
            if is_not_a_lock(os.lstat(lock_path)) or holds_no_pid(lock_path):
                raise InputError(f"{lock_path} is not a run's lock (a link, a folder, a file of other data?): "
                                 "move it away, then run again")  # fmt: skip
        try:
            fd, writable = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644), True
        except PermissionError:  # a read-only LOCK (another user's): locked to test it, and replaced if stale
            if not os.path.lexists(lock_path):
                raise  # no LOCK: the folder is read-only
            try:
                fd, writable = os.open(lock_path, os.O_RDONLY | os.O_NOFOLLOW), False
            except FileNotFoundError:
                continue
            except PermissionError:
                what = f"{lock_path} is another user's and cannot be read: if no run of theirs uses the folder"
                raise InputError(f"{what}, remove it; else choose another --logdir") from None
        try:
            if not flock_now(fd, lock_path, writable):
                continue  # held by a live process (or a probe)
            if not os.path.samestat(os.fstat(fd), os.stat(lock_path)) or is_not_a_lock(os.fstat(fd)):
                continue  # not the file now in place (the finally closes it)
            if not writable:
                os.remove(lock_path)  # stale, and the next pass makes this process's own
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            HELD[fd] = lock_path
            return fd
        except FileNotFoundError:  # removed meanwhile
            continue
        finally:
            if fd not in HELD:
                os.close(fd)
    return None


def flock_now(fd: int, lock_path: str, writable: bool) -> bool:
    """Lock the open file ``fd`` without waiting: True when granted, False when a live process holds it.
    InputError when the file system has no locks (an empty LOCK opened for writing, maybe made by ``take``, is
    removed: nobody holds a lock there)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:  # ENOLCK, EOPNOTSUPP: nobody holds a lock on this file system
        with contextlib.suppress(OSError):
            if writable and os.fstat(fd).st_size == 0:
                os.remove(lock_path)
        where = f"{os.path.dirname(lock_path)} is on a file system without file locks ({e.strerror})"
        raise InputError(f"{where}: choose a --logdir on another disk") from None


def release(fd: int, lock_path: str) -> None:
    """Remove the LOCK if it is still the file ``fd`` locked (not one made since in its place), then unlock it.
    Nothing in a forked child, whose copy ``close_in_child`` closed (its number may be another file's now)."""
    if fd not in HELD:
        return
    with contextlib.suppress(OSError):  # a folder made read-only mid-run: its own error is the one shown
        if os.path.samestat(os.fstat(fd), os.stat(lock_path)):
            os.remove(lock_path)  # while locked: whoever locks the file next finds it gone (take)
    HELD.pop(fd)
    os.close(fd)


def is_not_a_lock(st: os.stat_result) -> bool:
    """A symbolic or hard link, a folder, a FIFO: a file whose writing would reach another (a LOCK being removed,
    with no link left, is none of these)."""
    return not stat.S_ISREG(st.st_mode) or st.st_nlink > 1


def holds_no_pid(lock_path: str) -> bool:
    """A file with something else in it than the process id a run writes (empty: a run killed before it wrote)."""
    try:
        fd = os.open(lock_path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW)
        try:
            text = os.read(fd, 32)
        finally:
            os.close(fd)
    except OSError:
        return False  # unreadable (another user's): take says so
    return bool(text) and not text.strip().isdigit()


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
