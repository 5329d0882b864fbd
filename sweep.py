"""Run a grid of a2cer.py settings times seeds as parallel processes, then summarise them.

    python sweep.py --out runs/sweep-cartpole --env CartPole-v1 --total-steps 300000 --seeds 1 2 3 4 5 \\
        --threshold 475 --setting "--buffer 0" --setting "--buffer 10 --sample 5"

Each run is ``a2cer.py <setting> --env E --seed S --total-steps N --logdir OUT/<name>__seed<S>`` in its own
process, limited to one BLAS thread so that the workers do not fight over cores. A run whose
``summary.json`` says it finished is skipped, so an interrupted sweep resumes where it stopped. The
summary gives, per setting, how many seeds reached the threshold, the median steps to it (the paper's
Sec. III-C metric: running mean of the last 100 episodes), and the median final running mean.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

import numpy as np

import plots

HERE = os.path.dirname(os.path.abspath(__file__))


def run_name(setting: str) -> str:
    """A directory name for a setting: "--buffer 10 --sample 5" -> "buffer10_sample5"."""
    name = re.sub(r"[^A-Za-z0-9.]+", "_", setting.replace("--", " ")).strip("_")
    return name or "defaults"


def finished(run_dir: str) -> bool:
    path = os.path.join(run_dir, "summary.json")
    try:
        with open(path) as f:
            return not json.load(f)["interrupted"]
    except (OSError, ValueError, KeyError):
        return False


def run_one(args: list[str], log_path: str) -> int:
    """One a2cer.py process with a single BLAS thread; its output goes to ``log_path``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "w") as log:
        cmd = [sys.executable, os.path.join(HERE, "a2cer.py"), *args]
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env).returncode


def summarise(out: str, settings: list[str], seeds: list[int], threshold: float | None, window: int) -> str:
    """A Markdown table: per setting, seeds at the threshold, median steps to it, median final mean."""
    head = "| setting | seeds | reached threshold | median steps to threshold | median final running mean |"
    lines = [head, "|---|---|---|---|---|"]
    for setting in settings:
        hits, finals = [], []
        for seed in seeds:
            steps, returns = plots.read_monitor(os.path.join(out, f"{run_name(setting)}__seed{seed}"))
            finals.append(plots.running_mean(returns, window)[-1] if len(returns) else np.nan)
            hit = plots.steps_to_threshold(steps, returns, threshold, window) if threshold is not None else None
            if hit is not None:
                hits.append(hit)
        reached = f"{len(hits)}/{len(seeds)}" if threshold is not None else "-"
        median_hit = f"{np.median(hits):,.0f}" if hits else "-"
        lines.append(f"| `{setting}` | {len(seeds)} | {reached} | {median_hit} | {np.median(finals):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="sweep directory; each run gets OUT/<setting>__seed<S>")
    parser.add_argument("--env", required=True, help="Gymnasium id passed to every run")
    parser.add_argument("--setting", action="append", required=True, help="a2cer.py flags of one setting (repeat)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="seeds of every setting")
    parser.add_argument("--total-steps", type=int, required=True, help="steps of every run")
    parser.add_argument("--threshold", type=float, help="running-mean return that counts as solved")
    parser.add_argument("--window", type=int, default=100, help="running-mean window in episodes")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="runs at once")
    args = parser.parse_args(argv)

    os.makedirs(args.out, exist_ok=True)
    jobs = []
    for setting in args.setting:
        for seed in args.seeds:
            run_dir = os.path.join(args.out, f"{run_name(setting)}__seed{seed}")
            if not finished(run_dir):
                flags = [*shlex.split(setting), "--env", args.env, "--seed", str(seed)]
                flags += ["--total-steps", str(args.total_steps), "--logdir", run_dir, "--overwrite", "--quiet"]
                jobs.append((run_dir, flags))
    print(f"{len(jobs)} runs to do ({len(args.setting) * len(args.seeds) - len(jobs)} already finished)")
    t0, failed = time.time(), []
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        futures = {pool.submit(run_one, flags, os.path.join(run_dir, "stdout.log")): run_dir for run_dir, flags in jobs}
        for i, future in enumerate(as_completed(futures), 1):
            run_dir, rc = futures[future], future.result()
            if rc != 0:
                failed.append(run_dir)
            status = "ok" if rc == 0 else f"FAILED (exit {rc}, see {run_dir}/stdout.log)"
            print(f"[{i}/{len(jobs)}] {time.time() - t0:7.0f}s  {os.path.basename(run_dir)}  {status}", flush=True)
    if failed:
        print(f"sweep.py: {len(failed)} runs failed: {failed}", file=sys.stderr)
        return 1
    table = summarise(args.out, args.setting, args.seeds, args.threshold, args.window)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
