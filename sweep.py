"""Run a grid of a2cer.py settings times seeds as parallel processes, then summarise them.

    python sweep.py --out runs/cartpole --env CartPole-v1 --total-steps 300000 --seeds 1 2 3 4 5 \\
        --threshold 475 --setting "--buffer 0" --setting "--buffer 10 --sample 5"
    python sweep.py --out runs/table2 --table2 --envs CartPole-v1 MountainCar-v0 --seeds 1 2 3
    python sweep.py --out runs/table2 --table2 --ray local        # the same sweep as Ray tasks

Each run is ``a2cer.py <setting> <--flags> --env E --seed S --total-steps N`` in a process of its own with
one BLAS thread, so that the workers do not fight over cores, and lands in ``OUT/<env>/<setting>__seed<S>``
(its output in ``stdout.log`` there: its first lines, a progress line every 10 s, how it ended). A run whose
``summary.json`` says it finished its steps is skipped; a local run stopped before its end, or asked for more
steps, goes on from its last checkpoint (``a2cer.py --resume``), so an interrupted sweep resumes where it
stopped, long runs included; Ctrl-C or a kill of the sweep stops its runs checkpointed. ``--table2`` runs the
settings of the paper's Table II (``plots.TABLE2_GRIDS``) for each environment. The summary gives, per
setting, how many seeds end at the threshold, the median steps to it over the seeds that reached it (the
paper's Sec. III-C metric, a running average: ours over the last 100 episodes), the median and worst final
running mean, the seeds that collapsed (ended below half of their own best running mean) and the median wall time of a
run (all its parts, for a resumed one); it is also written to ``OUT/summary.md``, beside the tables of earlier
sweeps into OUT for other envs and settings. The same command with
``--summary`` prints it for the runs finished so far and runs nothing (a look at a sweep in progress).

With ``--ray ADDRESS`` (``pip install -r requirements-ray.txt``) every run is a Ray task on that cluster
(``--ray local`` starts one on this machine). A task runs in a temporary folder and returns the files of
its run, which are written to the same layout as a local sweep's.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np

import cli
import plots
import runs
from envs import InputError

HERE = os.path.dirname(os.path.abspath(__file__))


@dataclass
class Job:
    """One run of the sweep."""

    env: str
    setting: str
    seed: int
    flags: list[str]  # the a2cer.py arguments, without --logdir
    run_dir: str


def run_name(setting: str) -> str:
    """A directory name for a setting: "--buffer 10 --log-std-init -0.5" -> "buffer_10_log-std-init_-0.5"."""
    name = re.sub(r"[^A-Za-z0-9.\-]+", "_", re.sub(r"(^|\s)--", " ", setting)).strip("_")
    return name or "defaults"


def total_steps(job: Job) -> str:
    return job.flags[job.flags.index("--total-steps") + 1]


def finished(job: Job) -> bool:
    """The run has a summary of a run that was not stopped, with at least the steps the sweep asks for."""
    try:
        with open(os.path.join(job.run_dir, "summary.json")) as f:
            summary = json.load(f)
        return not summary["interrupted"] and summary["steps"] >= int(total_steps(job))
    except (OSError, ValueError, KeyError, TypeError):  # TypeError: a summary edited by hand ([], "steps": "x")
        return False


ONE_BLAS_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run_job(flags: list[str], code_dir: str | None = None) -> tuple[int, dict[str, bytes]]:
    """One a2cer.py run in a temporary folder, with one BLAS thread. -> (exit code, the files of its run).

    ``code_dir`` holds a2cer.py; None means the current folder (a Ray task's working_dir).
    """
    script = os.path.join(code_dir or os.getcwd(), "a2cer.py")
    with tempfile.TemporaryDirectory(prefix="a2cer-sweep-") as tmp:
        logdir = os.path.join(tmp, "run")
        cmd = [sys.executable, script, *flags, "--logdir", logdir, "--save", os.path.join(logdir, "model.npz")]
        out = subprocess.run(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, **ONE_BLAS_THREAD}
        )
        files = {"stdout.log": out.stdout}
        if os.path.isdir(logdir):
            for name in os.listdir(logdir):
                with open(os.path.join(logdir, name), "rb") as f:
                    files[name] = f.read()
        return out.returncode, files


def run_in_place(job: Job) -> tuple[int, dict[str, bytes]]:
    """One local run written straight into ``job.run_dir``, with one BLAS thread; its output is appended to
    stdout.log there. A run stopped before its end (it has a checkpoint, no finished summary) is resumed from
    it, so a long run keeps its progress across an interrupted sweep. -> (exit code, no files to store)."""
    if os.path.isfile(os.path.join(job.run_dir, "model.npz")):
        flags = ["--resume", job.run_dir, "--total-steps", total_steps(job), "--no-quiet"]  # an older sweep's: --quiet
    else:  # new, or stopped before its first checkpoint: nothing of it can be kept
        flags = [*job.flags, "--logdir", job.run_dir, "--overwrite"]
    os.makedirs(job.run_dir, exist_ok=True)
    with open(os.path.join(job.run_dir, "stdout.log"), "ab") as log:
        cmd = [sys.executable, os.path.join(HERE, "a2cer.py"), *flags]
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **ONE_BLAS_THREAD})
        RUNNING.add(proc)
        try:
            for signum in STOPPED:  # a kill that came as it started: passed on here (stop_runs did not see it)
                proc.send_signal(signum)
            return proc.wait(), {}
        finally:
            RUNNING.discard(proc)


RUNNING: set[subprocess.Popen] = set()  # the local runs going on
STOPPED: list[int] = []  # the signal that stops the sweep, once one has
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # handled by stop_runs


def stop_runs(signum: int, _frame) -> None:
    """SIGINT or SIGTERM: passed on to the local runs, which stop checkpointed, then, at the first, the sweep ends
    once they have (no queued run starts). A Ctrl-C reaches the runs too (the process group); a kill of the sweep
    alone did not: at the default action it ended at once and its runs trained on to their end, unseen. A second
    signal is passed on only: it cut the wait for the runs short."""
    first = not STOPPED
    STOPPED.append(signum)
    for proc in list(RUNNING):
        proc.send_signal(signum)
    if first:
        raise KeyboardInterrupt


def store(run_dir: str, files: dict[str, bytes]) -> None:
    """Write a run's files into ``run_dir``, each atomically, ``summary.json`` last (it marks a finished run)."""
    os.makedirs(run_dir, exist_ok=True)
    for name in sorted(files, key=lambda n: n == "summary.json"):
        runs.write_atomic(os.path.join(run_dir, name), files[name])


def with_real_paths(files: dict[str, bytes], run_dir: str) -> dict[str, bytes]:
    """The run's files with config.json and summary.json pointing at ``run_dir`` (it ran in a temporary folder)."""
    real = {"logdir": run_dir, "save": os.path.join(run_dir, "model.npz"), "model": os.path.join(run_dir, "model.npz")}
    out = dict(files)
    for name, block in (("config.json", "config"), ("summary.json", None)):
        if name in files:
            doc = json.loads(files[name])
            target = doc[block] if block else doc
            target.update({k: v for k, v in real.items() if k in target})
            out[name] = (json.dumps(doc, indent=2) + "\n").encode()
    return out


def run_local(jobs: list[Job], workers: int) -> Iterator[tuple[Job, int, dict[str, bytes]]]:
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {pool.submit(run_in_place, job): job for job in jobs}
        for future in as_completed(futures):
            yield (futures[future], *future.result())
    finally:  # Ctrl-C: the runs going on checkpoint and stop (the signal reaches them too); no queued one starts
        pool.shutdown(wait=True, cancel_futures=True)


def run_ray(jobs: list[Job], address: str) -> Iterator[tuple[Job, int, dict[str, bytes]]]:
    try:
        import ray
    except ImportError:
        raise SystemExit("sweep.py: error: --ray needs Ray: pip install -r requirements-ray.txt") from None
    excludes = [".venv", "venv", "runs", ".git", "figures", "__pycache__", ".pytest_cache", ".ruff_cache"]
    runtime_env = {"working_dir": HERE, "excludes": excludes}
    handlers = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}  # stop_runs (main)
    ray.init(address=None if address == "local" else address, runtime_env=runtime_env, log_to_driver=False)
    for signum, handler in handlers.items():  # ray.init put its own in their place (SIGTERM: sys.exit(15))
        signal.signal(signum, handler)
    try:
        task = ray.remote(num_cpus=1)(run_job)
        pending = {task.remote(job.flags): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done[0])
            yield (job, *ray.get(done[0]))
    finally:
        ray.shutdown()


def common_flags(setting: str, flags: str) -> list[str]:
    """``--flags`` for one setting. A replay correction is left out of a setting without replay (``--buffer
    0``): there is nothing to correct (a2cer.py refuses it), and the baseline of a corrected Table II is A2C."""
    if re.search(r"(^|\s)--buffer[= ]0(\s|$)", setting):
        flags = re.sub(r"(^|\s)--correction[= ]\S+", " ", flags)
    return shlex.split(flags)


def make_jobs(args: argparse.Namespace) -> list[Job]:
    jobs = []
    for env in args.envs:
        settings = plots.table2_settings(env) if args.table2 else args.setting
        steps = args.total_steps or plots.TABLE2_ENVS[env][1]
        for setting in settings:
            for seed in args.seeds:
                flags = [*shlex.split(setting), *common_flags(setting, args.flags), *sweep_flags(env, seed, steps)]
                run_dir = os.path.join(args.out, env, f"{run_name(setting)}__seed{seed}")
                jobs.append(Job(env, setting, seed, flags, run_dir))
    return jobs


def sweep_flags(env: str, seed: int, steps: int) -> list[str]:
    """The a2cer.py flags the sweep gives each run after its setting and --flags (and --logdir: ``run_dir``)."""
    return ["--env", env, "--seed", str(seed), "--total-steps", str(steps)]


SWEEPS_OWN = {"env", "seed", "total_steps", "logdir", "save", "overwrite"}  # of each run: the sweep sets them


def bad_job(jobs: list[Job]) -> str | None:
    """The first job that a2cer.py would refuse (an unknown flag, a value out of range, an env it cannot make),
    that gives a flag the sweep sets itself (``SWEEPS_OWN``, --resume, --eval), that shares its folder with another
    (a repeated seed or setting), or whose folder holds a run of other settings (another --flags: it would be
    taken as finished, or resumed), found before any run starts; -> its one-line message, or None."""
    import a2cer  # here only to check the flags: each run gets one BLAS thread (ONE_BLAS_THREAD)

    folders = collections.Counter(job.run_dir for job in jobs)
    for job in jobs:
        if folders[job.run_dir] > 1:
            return f"two runs of the sweep would share {job.run_dir}: give each seed and setting once"
        for path in (os.path.dirname(job.run_dir), job.run_dir):  # OUT/<env>, OUT/<env>/<setting>__seed<S>
            if os.path.lexists(path) and not os.path.isdir(path):
                return f"{path} is a file where the sweep makes a folder: move it away or give another --out"
        given = job.flags[: -len(sweep_flags(job.env, job.seed, 0))]  # the setting's and --flags'
        try:
            args = cli.parse(a2cer.Config, job.flags)[0]
            mine, resume, episodes, _ = cli.parse(a2cer.Config, given)
        except InputError as e:  # a malformed flag
            return f"--setting {job.setting!r}: {str(e).removesuffix(' (see --help)')} (see a2cer.py --help)"
        owned = [cli.flag(k) for k in sorted(SWEEPS_OWN & set(mine))]
        owned += ["--resume"] * (resume is not None) + ["--eval"] * (episodes is not None)
        if owned:
            return f"--setting {job.setting!r} with --flags: {', '.join(owned)} is the sweep's to give each run"
        try:
            config = a2cer.resolve(a2cer.preset_config(**args))
            cli.validate(config)
        except InputError as e:
            return f"--setting {job.setting!r} on {job.env}: {e}"
        if differ := other_settings(job.run_dir, config):
            return f"{job.run_dir} holds a run with other settings ({differ}): give another --out"
    return None


def other_settings(run_dir: str, config) -> str | None:
    """The settings in which the run in ``run_dir`` (its config.json) differs from ``config``, or None (no run there,
    or the same; --total-steps and the logging intervals may differ: a finished run is trained on to more steps)."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            stored = json.load(f)["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # no run there yet (or not a readable one: a2cer.py refuses it in turn)
    return "; ".join(f"{k} {theirs}, not {ours}" for k, theirs, ours in cli.differing_settings(stored, config)) or None


def collapsed(returns: np.ndarray, window: int) -> bool:
    """A run that ends below half of its own best running mean (for negative returns, below twice it)."""
    rm = running_mean_full(returns, window)
    best, final = rm.max(), rm[-1]
    return bool(final < best / 2 if best > 0 else final < best * 2)


def running_mean_full(returns: np.ndarray, window: int) -> np.ndarray:
    """The running mean from the first full window on (all of it if the run has fewer episodes)."""
    rm = plots.running_mean(returns, window)
    return rm[window - 1 :] if len(rm) >= window else rm


def wall_seconds(run_dir: str) -> float:
    """A run's wall seconds over all its parts (a resumed run's too); NaN when not recorded. Summaries of
    versions before ``seconds_total`` hold only ``seconds``: the last part's."""
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            summary = json.load(f)
        total = summary.get("seconds_total", summary["seconds"])
        return np.nan if total is None else float(total)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return np.nan


def summarise(jobs: list[Job], threshold: Callable[[str], float | None], window: int) -> str:
    """Markdown tables, one per env: per setting, the seeds whose final running mean is at the threshold, the
    seeds that reached it and their median steps to it, the median and worst final running mean, the collapsed
    seeds (see ``collapsed``) and the median wall time of a run."""
    lines = []
    for env in dict.fromkeys(job.env for job in jobs):
        limit = threshold(env)
        lines += [f"### {env} (threshold {limit})", ""]
        lines += [
            "| setting | seeds at the threshold at the end | median steps to it (seeds that reached it) "
            "| median final | worst final | collapsed | median wall s |"
        ]
        lines += ["|---|---|---|---|---|---|---|"]
        for setting in dict.fromkeys(job.setting for job in jobs if job.env == env):
            runs = [job.run_dir for job in jobs if job.env == env and job.setting == setting]
            hits, finals, collapses = [], [], 0
            for run_dir in runs:
                steps, returns = plots.read_monitor(run_dir)
                finals.append(plots.running_mean(returns, window)[-1] if len(returns) else np.nan)
                hit = plots.steps_to_threshold(steps, returns, limit, window) if limit is not None else None
                hits += [hit] if hit is not None else []
                collapses += collapsed(returns, window) if len(returns) else 0
            at_end = f"{sum(f >= limit for f in finals)}/{len(runs)}" if limit is not None else "-"
            if limit is None:
                median_hit = "-"
            else:
                median_hit = f"{np.median(hits):,.0f} ({len(hits)} reached)" if hits else "- (0 reached)"
            walls = [w for w in map(wall_seconds, runs) if not np.isnan(w)]
            wall = f"{np.median(walls):.0f}" if walls else "-"
            wall += f" ({len(walls)} recorded)" if 0 < len(walls) < len(runs) else ""
            lines.append(
                f"| `{setting}` | {at_end} | {median_hit} | {np.median(finals):.1f} | {np.min(finals):.1f} "
                f"| {collapses}/{len(runs)} | {wall} |"
            )
        lines.append("")
    return "\n".join(lines)


def merge_summaries(old: str, new: str) -> str:
    """``new`` (``summarise``'s tables) with what ``old``, the summary.md of earlier sweeps into the same OUT,
    holds beyond it: the text before its first table (notes), the tables of other envs and, in an env of both,
    the rows of other settings."""

    def tables(text: str) -> dict[str, list[str]]:  # env -> "### env ...", "", header, "|---|", one row a setting
        return {block.split(" (")[0]: ("### " + block).rstrip("\n").split("\n") for block in text.split("### ")[1:]}

    merged = tables(old)
    for env, lines in tables(new).items():
        settings = {row.split(" | ")[0] for row in lines[4:]}
        merged[env] = lines + [row for row in merged.get(env, [])[4:] if row.split(" | ")[0] not in settings]
    notes = old.split("### ")[0].strip()
    return "\n\n".join([*([notes] if notes else []), *("\n".join(lines) for lines in merged.values())]) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.error = lambda message: parser.exit(2, f"sweep.py: error: {message} (see --help)\n")  # one line
    parser.add_argument("--out", required=True, help="sweep folder; each run gets OUT/<env>/<setting>__seed<S>")
    parser.add_argument("--env", "--envs", dest="envs", nargs="+", help="Gymnasium ids (with --table2: a subset)")
    parser.add_argument(
        "--setting",
        action="append",
        help="a2cer.py flags of one setting, quoted (repeat the option); one flag alone: --setting=--norm-reward",
    )
    parser.add_argument("--table2", action="store_true", help="the settings of the paper's Table II per env")
    parser.add_argument(
        "--flags", default="", help='flags added to every run, e.g. "--correction vtrace"; one flag: --flags=--workers'
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[1, 2, 3], help="seeds of every setting (default: 1 2 3)"
    )
    parser.add_argument("--total-steps", type=int, help="steps of every run (needed; --table2: per-env defaults)")
    parser.add_argument("--threshold", type=float, help="running-mean return that counts as solved")
    parser.add_argument(
        "--window", type=int, default=100, help="running-mean window in episodes (default: %(default)s)"
    )
    parser.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="local runs at once (default: the cores, %(default)s)"
    )
    parser.add_argument(
        "--summary", action="store_true", help="print the summary of the runs finished so far and run nothing"
    )
    parser.add_argument("--ray", metavar="ADDRESS", help="run on the Ray cluster at ADDRESS ('local': start one)")
    args = parser.parse_args(argv)
    for name in ("workers", "window"):  # a window below 1 would fail only once every run has trained
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.table2:
        unknown = sorted(set(args.envs or []) - set(plots.TABLE2_ENVS))
        if unknown or args.setting:
            parser.error(f"--table2 takes --envs from {', '.join(plots.TABLE2_ENVS)} and no --setting")
        args.envs = args.envs or list(plots.TABLE2_ENVS)
    elif not (args.envs and args.setting and args.total_steps):
        parser.error("give --env, --setting (one or more) and --total-steps, or --table2")
    existing = args.out  # the folder, or the nearest above it that exists
    while not os.path.lexists(existing):
        existing = os.path.dirname(os.path.abspath(existing))
    if not os.path.isdir(existing):
        parser.error(f"--out {args.out}: {existing} is not a folder: choose another --out")
    if not args.summary and not os.access(existing, os.W_OK | os.X_OK):  # a look at a sweep only reads it
        parser.error(f"--out {args.out}: cannot write to {existing}")
    if os.path.isdir(summary := os.path.join(args.out, "summary.md")):  # found once every run had trained
        parser.error(f"{summary} is a folder, where the sweep writes its summary: move it away")
    for text in [*(args.setting or []), args.flags]:
        try:
            shlex.split(text)
        except ValueError as e:  # an unclosed quote
            parser.error(f"cannot split {text!r} into a2cer.py flags ({e})")
    return args


def threshold(args: argparse.Namespace) -> Callable[[str], float | None]:
    """env -> the running mean that counts as solved: --threshold, else a2cer.py's (``runs.solved_threshold``;
    None for an env this installation cannot make, whose runs were made elsewhere)."""

    def solved(env: str) -> float | None:
        if args.threshold is not None:
            return args.threshold
        with contextlib.suppress(InputError):
            return runs.solved_threshold(env)
        return None

    return solved


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return sweep(args)
    except plots.RunDirError as e:  # a run's monitor.csv or config.json unreadable (edited by hand, a full disk)
        print(f"sweep.py: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk as a run's files or summary.md are stored
        where = f" {e.filename}" if e.filename else ""
        print(f"sweep.py: cannot write{where} ({e.strerror or e}): the runs stored so far are kept; once it can "
              "write, the same command finishes the rest", file=sys.stderr)  # fmt: skip
        return 1


def sweep(args: argparse.Namespace) -> int:
    """Run the sweep's unfinished runs (or, with --summary, none), then print and store its summary. -> exit code."""
    all_jobs = make_jobs(args)
    if message := bad_job(all_jobs):
        print(f"sweep.py: error: {message}", file=sys.stderr)
        return 2
    jobs = [job for job in all_jobs if not finished(job)]
    print(f"{len(jobs)} runs to do ({len(all_jobs) - len(jobs)} already finished)", flush=True)
    if args.summary:  # a look at a sweep in progress: the finished runs only, summary.md left as it is
        print(summarise([job for job in all_jobs if job not in jobs], threshold(args), args.window))
        return 0
    outcomes = run_ray(jobs, args.ray) if args.ray else run_local(jobs, args.workers)
    t0, failed = time.time(), []
    for i, (job, rc, files) in enumerate(outcomes, 1):
        store(job.run_dir, with_real_paths(files, job.run_dir))
        status = "ok" if rc == 0 else f"FAILED (exit {rc}, see {job.run_dir}/stdout.log)"
        failed += [job.run_dir] if rc != 0 else []
        print(
            f"[{i}/{len(jobs)}] {time.time() - t0:7.0f}s  {job.env}  {os.path.basename(job.run_dir)}  {status}",
            flush=True,
        )
    if failed:
        print(f"sweep.py: {len(failed)} runs failed: {failed}", file=sys.stderr)
        return 1

    table = summarise(all_jobs, threshold(args), args.window)
    path = os.path.join(args.out, "summary.md")  # earlier sweeps' tables of other envs and settings are kept
    old = open(path).read() if os.path.exists(path) else ""
    store(args.out, {"summary.md": merge_summaries(old, table).encode()})
    print(table)
    return 0


if __name__ == "__main__":
    for signum in STOP_SIGNALS:
        signal.signal(signum, stop_runs)
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # the local runs stop, checkpointed once they have begun
        for signum in STOP_SIGNALS:  # its runs have ended: a later signal must not cut the exit
            signal.signal(signum, signal.SIG_IGN)
        signum = STOPPED[0] if STOPPED else signal.SIGINT
        how = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
        print(f"sweep.py: {how}; the same command finishes the rest (local runs go on from their checkpoints, "
              "Ray runs start again)", file=sys.stderr)  # fmt: skip
        sys.exit(128 + signum)
