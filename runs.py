"""A run's folder: its output files, its checkpoint, and resuming it.

One run writes four files into its ``--logdir`` (and the checkpoint, ``model.npz`` by default):

    config.json    every setting, the preset applied, package versions, the BLAS kernels and thread count, git commit,
                   the working folder (and, once resumed, each earlier part's: ``earlier_parts``)
    monitor.csv    one row per finished episode: return r, length l, wall time t, thread, env step
    progress.csv   one row per --log-interval updates: PROGRESS_FIELDS
    summary.json   written at the end: steps, episodes, the final running mean, the threshold (``solved_threshold``)
                   and the first step at it, seconds of this part (by phase) and of all parts

A crash or a kill at any moment leaves a readable folder: whole files go through a temporary name and a rename
(``write_atomic``), CSV rows are flushed as written, and ``--resume`` drops the rows after its checkpoint's step.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import glob
import json
import math
import os
import shlex
import subprocess
import sys
import time
import zipfile
from collections import deque
from collections.abc import Callable
from typing import BinaryIO

import numpy as np

import cli
import nets
import plots
from envs import Envs, InputError, check_env_id, is_atari

PROGRESS_FIELDS = (
    "step updates fps return_mean return_median return_min return_max "
    "policy_loss value_loss entropy grad_norm explained_variance"
).split()


def temporary(path: str) -> str:
    """The temporary name ``write_atomic`` writes ``path`` through (``remove_stale_temporaries`` knows it)."""
    return f"{path}.tmp{os.getpid()}"


def write_atomic(path: str, content: str | bytes | Callable[[BinaryIO], None]) -> None:
    """Write ``content`` to a temporary file beside ``path``, then rename it over ``path``. ``content`` may be a
    function that writes the open (binary) file: a checkpoint is streamed to the disk, not made in memory first."""
    tmp = temporary(path)
    try:
        with open(tmp, "w" if isinstance(content, str) else "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def blas_function(name: str) -> Callable | None:
    """The function ``name`` ("openblas_get_corename", ...) of the OpenBLAS that NumPy has loaded (NumPy's wheels call
    it ``scipy_<name>64_``), or None for another BLAS."""
    numpy_dir = os.path.dirname(np.__file__)
    for path in glob.glob(os.path.join(numpy_dir, "..", "numpy.libs", "*openblas*")) + glob.glob(
        os.path.join(numpy_dir, ".dylibs", "*openblas*")
    ):
        try:
            lib = ctypes.CDLL(path)  # the library NumPy has loaded already: the same handle
        except OSError:
            continue
        for symbol in (f"scipy_{name}64_", f"scipy_{name}", name):
            if (function := getattr(lib, symbol, None)) is not None:
                return function
    return None


def blas_core() -> str | None:
    """The CPU kernels NumPy's OpenBLAS runs ("SkylakeX", "Haswell", ...), or None for another BLAS.

    OpenBLAS picks them from the CPU (SkylakeX on one with AVX-512); ``OPENBLAS_CORETYPE`` overrides the pick.
    """
    get_corename = blas_function("openblas_get_corename")
    if get_corename is None:
        return None
    get_corename.restype = ctypes.c_char_p
    return get_corename().decode()


def thread_count(value: str | None) -> str | None:
    """``value`` as a positive count of threads ("2" for " 2" or "02"), or None (unset, 0, "abc")."""
    text = (value or "").strip()
    return str(int(text)) if text.isdecimal() and int(text) > 0 else None


def default_blas_threads(env_id: str) -> str:
    """The BLAS threads of a new run of ``env_id`` where none are given: two for Atari, whose CNN products take the
    core that the emulator workers leave idle while the network runs (bench.py, Pong: A2C 1.12-1.31x and replay
    1.39-1.47x the steps/s of one thread), else one (an MLP's small products: docs/results.md, Speed)."""
    return "2" if is_atari(env_id) else "1"


def training_blas_threads(config, given: str | None) -> str:
    """The BLAS threads a run trains (or is evaluated) with: ``given`` (OPENBLAS_NUM_THREADS as the user set it), else
    the count a resumed run had (its config.json: the seeds repeat with it), else ``default_blas_threads``."""
    if count := thread_count(given):
        return count
    parts = earlier_parts(os.path.join(config.logdir, "config.json")) if config.resume else []
    with contextlib.suppress(KeyError, TypeError, AttributeError):  # a part with no count recorded (or by hand)
        if parts and (count := thread_count(parts[-1]["blas_threads"]["OPENBLAS_NUM_THREADS"])):
            return count
    return default_blas_threads(config.env)


def use_blas_threads(threads: str) -> None:
    """Run NumPy's OpenBLAS with ``threads`` (a count) from now on, and write the count it runs with (it caps it at
    its limit) into OPENBLAS_NUM_THREADS, which config.json records and a resume command repeats (OpenBLAS reads
    the variable only as it loads). The Atari CNN's im2col and col2im copies run in as many threads
    (``nets.COPY_THREADS``). Nothing for another BLAS, or a value that is no count."""
    set_num_threads, count = blas_function("openblas_set_num_threads"), thread_count(threads)
    if set_num_threads is not None and count is not None:
        set_num_threads(int(count))
        os.environ["OPENBLAS_NUM_THREADS"] = str(blas_function("openblas_get_num_threads")())
        nets.COPY_THREADS = int(os.environ["OPENBLAS_NUM_THREADS"])


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for the next allocation instead of giving it back to the kernel.

    An Atari update allocates hundreds of MB of temporaries (the CNN's im2col matrices, activations and their
    gradients). By default glibc maps each block of over 32 MB from the kernel and unmaps it when freed, so the
    kernel zeroes its pages afresh at every update (about 6,500 page faults per Pong replay update). With no block
    mapped on its own (M_MMAP_MAX 0, which every glibc accepts) and trimming off, those blocks come from the heap
    again, as small ones do. The numbers a run computes are the same bit for bit. -> False where the C library is
    not glibc (nothing changes there).
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # glibc's malloc.h
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


def run_info() -> dict:
    """Package versions, the BLAS kernels and thread count and the git commit, recorded in config.json.

    The kernels and the thread count are part of the result: the same seed and flags repeat bit for bit with
    the same ``blas_core`` and ``OPENBLAS_NUM_THREADS``, but other kernels or another thread count round the
    matrix products differently, and a run then takes other steps.
    """
    import importlib.metadata

    import gymnasium

    info = {"python": sys.version.split()[0], "numpy": np.__version__, "gymnasium": gymnasium.__version__}
    for package in ("mujoco", "ale-py"):
        try:
            info[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            info[package] = None
    info["blas_core"] = blas_core()
    info["blas_threads"] = {k: v for k, v in sorted(os.environ.items()) if k.endswith("_NUM_THREADS")}
    info["cwd"] = os.getcwd()  # where the run's relative paths start (a --resume from elsewhere finds them)
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        info["git_commit"] = commit.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


def earlier_parts(config_path: str) -> list[dict]:
    """The run information (``run_info``, and where a part resumed) of every part config.json has recorded
    ([] when it is missing or unreadable: a resume from Python needs only the checkpoint)."""
    try:
        with open(config_path) as f:
            doc = json.load(f)
        last = {k: v for k, v in doc.items() if k not in ("config", "preset", "earlier_parts")}
        return [*doc.get("earlier_parts", []), last]
    except (OSError, ValueError, AttributeError, TypeError):
        return []


class RunLog:
    """The CSV files of one run in ``logdir``, flushed as they are written; config.json at the start (and a killed
    part's temporary files removed).

    On resume the rows written after the checkpoint's step are dropped (the run repeats those steps),
    and new rows are appended, so the files have no duplicated or missing rows.
    """

    def __init__(self, config, preset: dict, resume_step: int | None = None):
        os.makedirs(config.logdir, exist_ok=True)
        config_path = os.path.join(config.logdir, "config.json")
        doc = {"config": dataclasses.asdict(config), "preset": preset, **run_info()}
        monitor_path = os.path.join(config.logdir, "monitor.csv")
        progress_path = os.path.join(config.logdir, "progress.csv")
        self.save, self.t_start, self.kept_returns = config.save, time.time(), []
        if resume_step is None:
            header = "#" + json.dumps({"t_start": self.t_start, "env_id": config.env}) + "\nr,l,t,thread,step\n"
            files = {monitor_path: header, progress_path: ",".join(PROGRESS_FIELDS) + "\n"}
        else:  # both logs read and checked before any file is written; this part's versions, the earlier parts kept
            doc.update(resumed_at_step=resume_step, earlier_parts=earlier_parts(config_path))
            monitor, progress = rows_until(monitor_path, 2, resume_step), rows_until(progress_path, 1, resume_step)
            try:
                self.t_start = json.loads(monitor[0][1:])["t_start"]
                self.kept_returns = [float(line.split(",")[0]) for line in monitor[2:]]
            except (ValueError, KeyError, TypeError) as e:
                raise InputError(f"cannot resume: {monitor_path} is malformed ({type(e).__name__}: {e})") from None
            files = {monitor_path: "\n".join(monitor) + "\n", progress_path: "\n".join(progress) + "\n"}
        order = {config_path: json.dumps(doc, indent=2) + "\n", **files}  # a resume: the logs first, config.json last
        for path in order if resume_step is None else [*files, config_path]:
            try:
                write_atomic(path, order[path])
            except OSError as e:  # a full disk at the start: what is still good
                raise write_failed(path, e, config.save) from None
        remove_stale_temporaries(config)  # every check has passed
        self.episode_count = len(self.kept_returns)
        self.monitor = open(monitor_path, "a")
        self.progress = open(progress_path, "a")

    def episodes(self, episodes: list[tuple[float, int, int, int]]) -> None:
        """monitor.csv rows for (return, length, thread, env step) of each finished episode."""
        if episodes:  # one write an update, at most
            t = time.time() - self.t_start
            self.write(self.monitor, "".join(f"{r:.6g},{n},{t:.3f},{i},{step}\n" for r, n, i, step in episodes))
        self.episode_count += len(episodes)

    def row(self, row: dict) -> None:
        """One progress.csv row: the counters (step, updates) in full, the statistics to 6 digits."""
        cells = (str(v) if isinstance(v, int) else f"{v:.6g}" for v in (row[k] for k in PROGRESS_FIELDS))
        self.write(self.progress, ",".join(cells) + "\n")

    def write(self, f, text: str) -> None:
        """Write and flush; a full disk ends the run naming the last good checkpoint (resume drops a torn row)."""
        try:
            f.write(text)
            f.flush()
        except OSError as e:
            raise write_failed(f.name, e, self.save) from None

    def close(self) -> None:
        """Flush and close both files as far as the disk takes them (never hiding the error that ended a run)."""
        for f in (self.monitor, self.progress):
            with contextlib.suppress(OSError):
                f.close()


def rows_until(path: str, header_lines: int, last_step: int) -> list[str]:
    """The lines of the CSV at ``path`` without its rows whose ``step`` is above ``last_step``, nor a last row cut
    short (a full disk or a kill while writing it: no newline at its end)."""
    try:
        with open(path) as f:
            text = f.read()
        lines = text.splitlines()[: None if text.endswith("\n") else -1]
        col = lines[header_lines - 1].split(",").index("step")
        # float(): progress.csv files of earlier versions wrote steps of a million and more as 1.2e+06
        return lines[:header_lines] + [x for x in lines[header_lines:] if int(float(x.split(",")[col])) <= last_step]
    except (OSError, ValueError, IndexError) as e:
        raise InputError(f"cannot resume: {path} is missing or malformed ({type(e).__name__}: {e})") from None


def progress_row(step: int, update: int, progress: cli.ProgressLine, recent: deque, stats: dict) -> dict:
    """The PROGRESS_FIELDS of one progress.csv row: counters, speed, the last 100 returns, ``learn``'s stats."""
    r = np.array(recent) if recent else np.array([np.nan])
    return {
        "step": step,
        "updates": update,
        "fps": progress.steps_per_second(step),
        "return_mean": r.mean(),
        "return_median": np.median(r),
        "return_min": r.min(),
        "return_max": r.max(),
        **{k: stats[k] for k in ("policy_loss", "value_loss", "entropy", "grad_norm", "explained_variance")},
    }


OUTPUTS = ("config.json", "monitor.csv", "progress.csv", "summary.json")  # and the checkpoint, --save
DERIVED = ("curves.png",)  # made from OUTPUTS (plots.py's figure in the folder): --overwrite removes it too


def output_paths(config) -> list[str]:
    """The files a run writes: OUTPUTS in its folder, and its checkpoint."""
    return [*(os.path.join(config.logdir, f) for f in OUTPUTS), config.save]


def in_run_folder(path: str, config) -> bool:
    """Whether the file ``path`` is in the run's folder (``config.logdir``), through links too."""
    return os.path.realpath(os.path.dirname(os.path.abspath(path))) == os.path.realpath(config.logdir)


def remove_stale_temporaries(config) -> None:
    """Remove the temporary files (``<output>.tmp<pid>``) that a part of this run killed while writing an output
    left in its folder (a checkpoint's is as large as the checkpoint), if their process is gone. Outside the
    folder (a --save elsewhere) nothing is removed: a file there may be someone else's."""
    for path in output_paths(config):
        if not in_run_folder(path, config):
            continue
        for tmp in glob.glob(glob.escape(path) + ".tmp*"):
            pid = tmp[len(path) + len(".tmp") :]
            if not pid.isdigit():
                continue  # not a name this project writes
            with contextlib.suppress(OSError):  # PermissionError: another user's live process
                try:
                    os.kill(int(pid), 0)  # signal 0 only asks whether the process exists
                except ProcessLookupError:  # gone: its file is a left-over
                    os.remove(tmp)


def check_writable(path: str, flag: str, probe: str | None = None) -> None:
    """InputError unless a file can be created beside ``path`` (its folder exists and takes a file) under the
    temporary name it is written through (``probe``; by default ``plots.via_temporary``'s)."""
    if os.path.isdir(path):
        raise InputError(f"{flag} {path} is a folder: name a file")
    if (why := plots.unwritable(path, probe)) is not None:
        raise InputError(f"{flag} {path}: cannot write to {os.path.dirname(os.path.abspath(path))} ({why})")


def already_finished(config, summary: dict) -> dict:
    """--resume of a run that has trained all its --total-steps: say so (even with --quiet), write nothing.
    -> its summary."""
    mean = summary.get("return_mean_100")
    print(f"{config.logdir} has finished: {summary['steps']:,} steps, running mean "
          f"{'n/a' if mean is None else f'{mean:.1f}'}; to train longer, give a larger --total-steps")  # fmt: skip
    return summary


def remove_outputs(config) -> None:
    """With --overwrite: remove the earlier run's outputs and what was made from them (once every check has passed)."""
    if not config.overwrite:
        return
    for p in output_paths(config) + [os.path.join(config.logdir, f) for f in DERIVED]:
        with contextlib.suppress(FileNotFoundError):
            os.remove(p)


def check_resume(config, step: int, n_updates: int, update: int) -> dict | None:
    """Before a resumed run writes anything: refuse a --total-steps below the steps done; -> the run's
    summary when it has finished already (None when there is training left)."""
    if update > n_updates:
        raise InputError(f"--total-steps {config.total_steps:,} is below the {step:,} steps {config.logdir} has done")
    if update < n_updates:
        return None
    try:
        with open(os.path.join(config.logdir, "summary.json")) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return None  # no summary (a kill -9 at the very end): finishing writes it
    # An earlier part's summary (a kill after this checkpoint), or a stop's: finishing writes this one's
    finished = isinstance(summary, dict) and summary.get("steps") == step and not summary.get("interrupted")
    return summary if finished else None


def stored_settings(logdir: str, overrides: dict) -> dict:
    """The settings in ``logdir``'s config.json, to continue that run: a flag in ``overrides`` may repeat a
    stored value, but only cli.RESUME_OVERRIDES may change. The run's files stay in ``logdir`` wherever it
    was first made: its folder and a checkpoint inside it move with it."""
    if not os.path.isdir(logdir):
        parent = os.path.dirname(os.path.abspath(logdir))
        listed = sorted(os.listdir(parent)) if os.path.isdir(parent) else []
        runs = [d for d in listed if os.path.isfile(os.path.join(parent, d, "config.json"))]
        found = f"; run folders in {parent}: {', '.join(runs[:8])}{', ...' if len(runs) > 8 else ''}" if runs else ""
        raise InputError(f"cannot resume {logdir}: no such folder{found}")
    path = os.path.join(logdir, "config.json")
    try:
        with open(path) as f:
            doc = json.load(f)
        stored, base = doc["config"], doc.get("cwd") or os.getcwd()  # base: where its relative paths started
        first = os.path.join(base, stored.get("logdir") or ".")
        save = os.path.normpath(os.path.join(base, stored.get("save") or os.path.join(first, "model.npz")))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:  # AttributeError: "config": null
        raise InputError(f"cannot resume {logdir}: no readable config.json ({type(e).__name__}: {e})") from None
    if missing := [k for k in ("env", "seed", "nenvs", "nsteps") if k not in stored]:  # every version wrote them
        raise InputError(f"cannot resume {logdir}: its config.json has no {', '.join(missing)} (edited by hand?)")
    inside = os.path.relpath(save, first)
    save = os.path.join(logdir, inside) if not inside.startswith("..") else save  # the folder's own moves with it

    def repeated(k, v) -> bool:  # a flag giving the stored value, or no start-time action (--overwrite, --load)
        if k in ("save", "logdir"):  # the same file or folder, named from here
            return os.path.realpath(v) == os.path.realpath(save if k == "save" else logdir)
        return (k in ("overwrite", "load") and not v) or stored.get(k) == (list(v) if isinstance(v, tuple) else v)

    changed = {k for k, v in overrides.items() if not repeated(k, v)} - cli.RESUME_OVERRIDES
    if changed:
        flags = ", ".join(sorted(cli.flag(k) for k in changed))
        allowed = ", ".join(sorted(cli.flag(k) for k in cli.RESUME_OVERRIDES))
        raise InputError(f"--resume keeps the run's settings: {flags} cannot change (only {allowed} may)")
    return {**stored, "logdir": logdir, "save": save}


# ----------------------------------------------------------------------------------------------
# Checkpoints: one .npz with the parameters ("param/<key>"), the optimizer state ("rmsprop/<key>") and what a
# resumed run needs (env statistics, replay buffer, RNG, counters, config), written atomically.


def write_checkpoint(path: str, model: nets.ActorCritic, opt: nets.RMSProp, extra: dict | None = None) -> None:
    """Write ``model`` and ``opt`` (and ``extra`` arrays) to ``path`` atomically (``write_atomic``).

    Raises FloatingPointError, writing nothing, when a parameter is not finite.
    """
    for k, v in model.params.items():
        if not np.isfinite(v).all():
            raise FloatingPointError(f"parameter {k} is not finite: checkpoint not written")
    arrays = {f"param/{k}": v for k, v in model.params.items()}
    arrays.update({f"rmsprop/{k}": v for k, v in opt.state.items()})
    write_atomic(path, lambda f: np.savez(f, **arrays, **(extra or {})))


def read_checkpoint(path: str, model: nets.ActorCritic, opt: nets.RMSProp | None = None) -> dict[str, np.ndarray]:
    """Load parameters (and optimizer state) from ``path`` in place; returns the other arrays.

    Raises ValueError naming the key when a stored array is missing or has another shape, and
    ValueError when the file is not a readable checkpoint.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {e})") from e
    targets = [("param", model.params)] + ([("rmsprop", opt.state)] if opt is not None else [])
    for prefix, dest in targets:
        for k, v in dest.items():
            stored = arrays.get(f"{prefix}/{k}")
            if stored is None:
                raise ValueError(f"{path} has no {prefix}/{k}: it was saved from another network")
            if stored.shape != v.shape:
                needs = f"{prefix}/{k} has shape {stored.shape} but this network needs {v.shape}"
                raise ValueError(f"{path}: {needs} (another env, --hidden or --arch?)")
        for k, v in dest.items():
            v[...] = arrays[f"{prefix}/{k}"]
    return {k: v for k, v in arrays.items() if not k.startswith(("param/", "rmsprop/"))}


def save_checkpoint(run) -> None:
    """Write the checkpoint of ``run`` (an ``a2cer.Run``) to ``config.save``, atomically: the network,
    RMSProp, env statistics, replay buffer, RNG state and counters; refused while a parameter is non-finite.
    """
    extra = {
        **run.envs.state_dict(),
        **(run.replay.state_dict() if run.replay is not None else {}),
        "config": np.array(json.dumps({**dataclasses.asdict(run.config), "cwd": os.getcwd()})),  # cwd: the paths' start
        "rng": np.array(json.dumps(run.rng.bit_generator.state)),
        "counters": np.array([run.step, run.update]),
        "seconds": np.array(total_seconds(run)),  # a resume adds its own to them
    }
    try:
        write_checkpoint(run.config.save, run.model, run.opt, extra)
    except OSError as e:  # a full disk: say what could not be written and what is still good
        raise write_failed(run.config.save, e, run.config.save) from None


def total_seconds(run) -> float:
    """Wall seconds of ``run`` over all its parts; NaN when resumed from a checkpoint that did not record them."""
    return run.earlier_seconds + time.time() - run.started


def write_failed(path: str, error: OSError, checkpoint: str) -> OSError:
    """The error that ends a run when ``path`` cannot be written (a full disk): what failed, and where it resumes."""
    return OSError(f"cannot write {path} ({error.strerror or error}); {last_checkpoint(checkpoint)}")


def last_checkpoint(path: str) -> str:
    """Where a stopped run can resume from: the checkpoint at ``path`` and its step, if it is readable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return f"the last good checkpoint is {path} at step {int(data['counters'][0]):,}: --resume goes on from it"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return "no checkpoint was written before it"


def checkpoint_owner(stored: dict) -> str:
    """The run folder that wrote a checkpoint, from its stored config (older ones hold no cwd: relative to here)."""
    return os.path.normpath(os.path.join(stored.get("cwd", ""), stored["logdir"]))


def read_checkpoint_config(path: str, env: str | None = None) -> dict:
    """The config stored in an A2CER checkpoint; InputError when the file is missing or unreadable, or
    when ``env`` is given and the checkpoint was trained on another env."""
    if not os.path.isfile(path):
        raise InputError(f"checkpoint {path} does not exist: give the model.npz of a finished or saved run")
    try:
        with np.load(path, allow_pickle=False) as data:
            stored = json.loads(str(data["config"]))
    except Exception as e:  # a truncated zip, a foreign .npz, bad JSON: all mean "not our checkpoint"
        detail = "a truncated file" if isinstance(e, EOFError | zipfile.BadZipFile) else "no stored config"
        raise InputError(f"{path} is not an A2CER checkpoint ({detail}): give the model.npz of a run") from None
    if env is not None and stored.get("env") != env:
        raise InputError(f"checkpoint {path} was trained on {stored.get('env')}, not {env}")
    return stored


def load_checkpoint(
    path: str, model: nets.ActorCritic, opt: nets.RMSProp | None, envs: Envs, config=None,
    rng: np.random.Generator | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Load a checkpoint into model, optimizer and env statistics, and for the --resume of ``config`` its random
    generator state into ``rng``; -> its other arrays. InputError if unfit, and for a resume if the checkpoint is
    another run's (a setting of the run differs) or lacks the generator state or step counters."""
    stored = read_checkpoint_config(path, envs.env_id)
    if config is not None and config.resume:
        if differ := sorted(cli.differing_settings(stored, config)):
            k, theirs, ours = differ[0]
            raise InputError(f"cannot resume {config.logdir}: {path} is another run's ({k}: {theirs}, here {ours})")
        owner, here = checkpoint_owner(stored), os.path.realpath(config.logdir)
        outside = os.path.dirname(os.path.realpath(path)) != here
        shared = (
            "cwd" in stored and os.path.realpath(owner) != here and os.path.isfile(os.path.join(owner, "config.json"))
        )
        if outside and shared:  # a copy of the folder that wrote it, sharing a checkpoint outside both
            raise InputError(f"cannot resume {config.logdir}: {path} is the checkpoint of {owner}: resume that run")
    try:
        extra = read_checkpoint(path, model, opt)
    except ValueError as e:
        raise InputError(str(e)) from None
    if config is not None and config.resume:  # the run goes on with them (a file made by hand may lack them)
        try:
            rng.bit_generator.state = json.loads(str(extra["rng"]))
            fits = extra["counters"].shape == (2,) and extra["counters"].dtype.kind in "iu"
        except (ValueError, KeyError, TypeError):
            fits = False
        if not fits:
            raise InputError(f"cannot resume {config.logdir}: {path} has no readable RNG state and step counters")
        if "seconds" in extra and (extra["seconds"].shape, extra["seconds"].dtype.kind in "fiu") != ((), True):
            raise InputError(f"cannot resume {config.logdir}: {path} holds wall seconds that are not a number")
    envs.load_state_dict(extra)
    return extra


# ----------------------------------------------------------------------------------------------
# The end of a run: summary.json, and what the terminal says (cli.end_message).


def finish(config, run, episodes: int, recent: deque, progress: cli.ProgressLine, signal_name: str | None) -> dict:
    """Write summary.json for ``run`` (an ``a2cer.Run``) and say how it ended: solved or not, by the env's reward
    threshold. A stop signalled in the last update or during the last checkpoint is no stop: the run has finished.
    -> the summary."""
    progress.done()
    signal_name = signal_name if run.update < run.n_updates else None
    threshold = solved_threshold(config.env)
    first = None
    if threshold is not None and episodes:
        steps, returns = plots.read_monitor(config.logdir)  # Sec. III-C: all threads' episodes in step order
        first = plots.steps_to_threshold(steps, returns, threshold)
    mean = float(np.mean(recent)) if recent else None
    summary = {
        "env": config.env,
        "logdir": config.logdir,
        "model": config.save,
        "steps": run.step,
        "updates": run.update,
        "episodes": episodes,
        "return_mean_100": mean,
        "threshold": threshold,
        "first_step_at_threshold": None if first is None else int(first),
        "seconds": time.time() - progress.t0,  # this process's: the run, or its resumed part
        "seconds_total": None if math.isnan(total := total_seconds(run)) else total,  # all parts
        "seconds_by_phase": {k: round(v, 3) for k, v in run.seconds.items()},
        "interrupted": signal_name is not None,
        "signal": signal_name,
    }
    path = os.path.join(config.logdir, "summary.json")
    try:
        write_atomic(path, json.dumps(summary, indent=2) + "\n")
    except OSError as e:  # a full disk at the end: the path, and that the same run's --resume writes it
        raise write_failed(path, e, config.save) from None
    if not config.quiet or signal_name:  # how to go on is said even under --quiet
        total = summary["seconds_total"]  # None: resumed from an older checkpoint, so this part's seconds alone
        wall = f"{summary['seconds']:.0f} s, this part" if total is None else f"{total:.0f} s"
        print(cli.end_message(run.step, wall, len(recent), mean, threshold, first, signal_name))
        logdir = cli.typed_path(config.logdir)  # ./-x, not -x (a flag)
        print(f"outputs in {config.logdir}; plot them with: {cli.command(plots.__file__, logdir)}")
        if signal_name:
            a2cer_py = os.path.join(os.path.dirname(plots.__file__), "a2cer.py")
            own = {"OPENBLAS_NUM_THREADS": default_blas_threads(config.env)}  # a2cer's own counts: 1, Atari's 2
            threads = [
                (k, v) for k, v in sorted(os.environ.items()) if k.endswith("_NUM_THREADS") and v != own.get(k, "1")
            ]
            same = "".join(f"{k}={shlex.quote(v)} " for k, v in threads)  # other counts: the seeds repeat with them
            print(f"continue with: {same}{cli.command(a2cer_py, '--resume', logdir)}")
    return summary


def solved_threshold(env: str) -> float | None:
    """The running mean that counts as solved: docs/results.md's (``plots.TABLE2_ENVS``: MountainCar -120, Hopper
    1000, HalfCheetah 1500, Humanoid 400, where Gymnasium has -110, 3800, 4800, none), else Gymnasium's (or None)."""
    if env in plots.TABLE2_ENVS:
        return plots.TABLE2_ENVS[env][2]
    return check_env_id(env).reward_threshold
