"""Speed of A2CER on this machine, as ratios measured in one run.

    python bench.py                       # CartPole-v1, Hopper-v5, PongNoFrameskip-v4; 16 envs x 5 steps
    python bench.py --env CartPole-v1 --json
    python bench.py --cnn                 # the Atari CNN layer by layer against np.matmul

For each env it measures (1) the raw steps/s of the same vector env the trainer uses (in worker
processes where training uses them: Atari), stepped with random actions; (2) training steps/s of A2C
(``--buffer 0``); (3) training steps/s with replay (``--buffer 10 --sample 5``); (4) each training
figure as a ratio of (1); (5) where the training time goes; (6) peak memory, and the memory growth
between the middle and the end of a longer replay run; for Atari games also (7) the same speeds in
emulator frames per second (4 per agent step); (8) the BLAS kernels (``runs.blas_core``) and threads. Pong is left
out of the default list when ale-py is not installed. The three speeds are measured in turn within each
repeat (so a noisy neighbour hits all of them alike) and each figure is the median over the repeats,
after a warm-up. Training is ``a2cer.train``'s own loop body, ``a2cer.update_once``, without the file
output; the time per phase is the one it records in every run's summary.json.

``--cnn`` times the Nature CNN of the Atari runs (float32 and the BLAS threads, as trained) layer by layer,
forward and backward, at the acting batch (16 observations) and the learning batch (16 x 5), against
``np.matmul`` alone on the matrices of the same shapes: each layer's GFLOP/s beside the matrix product's, the limit it
can approach on this machine, and the time outside the products (im2col copies, col2im, bias, ReLU).
"""

from __future__ import annotations

import a2cer  # first: it sets the BLAS threads before NumPy loads

# isort: split
import argparse
import json
import os
import resource
import signal
import sys
import time

import numpy as np

import cli
import envs
import nets
import runs
from envs import Envs, is_atari

ATARI_FRAME_SKIP = 4  # emulator frames per agent step (envs.atari_wrappers)


def rss_mb() -> float:
    """Resident memory of this process now, in MiB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def random_actions(envs: Envs, rng: np.random.Generator) -> np.ndarray:
    if envs.action_kind == "discrete":
        return rng.integers(0, envs.action_dim, envs.num_envs)
    return rng.uniform(envs.action_low, envs.action_high, (envs.num_envs, envs.action_dim))


def train_steps_per_second(run: a2cer.Run, seconds: float) -> float:
    """Run whole updates of ``a2cer.update_once`` for about ``seconds``; -> env steps per second of training."""
    start, t0 = run.step, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a2cer.update_once(run)
    return (run.step - start) / (time.perf_counter() - t0)


def run_updates(run: a2cer.Run, updates: int) -> None:
    for _ in range(updates):
        a2cer.update_once(run)


def raw_steps_per_second(envs: Envs, rng: np.random.Generator, seconds: float) -> float:
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        envs.step(random_actions(envs, rng))
        steps += envs.num_envs
    return steps / (time.perf_counter() - t0)


def bench_env(env_id: str, nenvs: int, nsteps: int, repeats: int, seconds: float) -> dict:
    base = dict(nenvs=nenvs, nsteps=nsteps, seed=0, quiet=True, logdir="/tmp/a2cer-bench")
    a2c = a2cer.start_run(a2cer.resolve(a2cer.preset_config(env_id, **base)))
    replay = a2cer.start_run(a2cer.resolve(a2cer.preset_config(env_id, buffer=10, sample=5, **base)))
    same_kind = dict(workers=a2c.config.workers, fire_reset=a2c.config.fire_reset)  # as the trainer's envs
    raw_envs = Envs(env_id, nenvs, seed=0, **same_kind)
    rng = np.random.default_rng(0)
    raw_envs.reset()
    run_updates(a2c, 5)  # warm-up; the replay run also fills its lists
    run_updates(replay, replay.config.buffer + 2)
    raw_steps_per_second(raw_envs, rng, seconds / 4)
    for run in (a2c, replay):
        run.seconds = dict.fromkeys(a2cer.PHASES, 0.0)
    raw, a2c_sps, replay_sps = [], [], []
    for _ in range(repeats):
        raw.append(raw_steps_per_second(raw_envs, rng, seconds))
        a2c_sps.append(train_steps_per_second(a2c, seconds))
        replay_sps.append(train_steps_per_second(replay, seconds))
    # Memory: the replay lists are full after 10 updates; RSS must stay flat from the middle to the end.
    updates = max(3, int(replay_sps[-1] * seconds / (nenvs * nsteps)))
    run_updates(replay, updates)
    middle = rss_mb()
    run_updates(replay, updates)
    end = rss_mb()
    result = {
        "env": env_id,
        "nenvs": nenvs,
        "nsteps": nsteps,
        "raw_sps": float(np.median(raw)),
        "a2c_sps": float(np.median(a2c_sps)),
        "replay_sps": float(np.median(replay_sps)),
        "frames_per_step": ATARI_FRAME_SKIP if is_atari(env_id) else 1,
        "workers": a2c.config.workers,
        "blas_core": runs.blas_core(),  # the BLAS kernels: they move the speed as they move the results
        "blas_threads": os.environ["OPENBLAS_NUM_THREADS"],  # as a2cer.build set them for this env
    }
    result["a2c_ratio"] = result["a2c_sps"] / result["raw_sps"]
    result["replay_ratio"] = result["replay_sps"] / result["raw_sps"]
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["rss_growth_mb"] = end - middle
    result["replay_storage_mb"] = replay.replay.data.nbytes / 2**20
    for name, run in (("a2c", a2c), ("replay", replay)):
        result[f"{name}_breakdown"] = {k: v / sum(run.seconds.values()) for k, v in run.seconds.items()}
    for vector_env in (raw_envs, a2c.envs, replay.envs):
        vector_env.close()
    return result


def seconds_per_call(fn, seconds: float) -> float:
    calls, t0 = 0, time.perf_counter()
    while calls < 3 or time.perf_counter() - t0 < seconds:
        fn()
        calls += 1
    return (time.perf_counter() - t0) / calls


def matmul_shapes(layer, x: np.ndarray, out: np.ndarray) -> tuple[tuple[tuple[int, int, int], ...], ...]:
    """(M, K, N) of each matrix product of ``layer``'s forward, then of its backward, for input x and output out."""
    if isinstance(layer, nets.Conv2d):  # im2col: one row per output position, one column per window entry
        m, kk, f = out.size // out.shape[3], layer.k * layer.k * x.shape[3], out.shape[3]
    elif isinstance(layer, nets.Linear):
        m, (kk, f) = x.shape[0], layer.params["W"].shape
    else:
        return (), ()
    backward = ((kk, m, f), (m, f, kk)) if layer.input_grad else ((kk, m, f),)  # dW = X^T dout, dx = dout W^T
    return ((m, kk, f),), backward


def bench_cnn(batch: int, repeats: int, seconds: float) -> list[dict]:
    """Per layer of the Atari CNN at ``batch``: forward and backward seconds and GFLOP/s, and the same for
    np.matmul alone on that layer's matrix shapes (measured in turn, median over ``repeats``)."""
    runs.keep_freed_memory()  # as in training (a2cer.start_run): the im2col matrices are not mapped afresh each call
    runs.use_blas_threads(runs.training_blas_threads(a2cer.Config(env="PongNoFrameskip-v4"), a2cer.BLAS_THREADS))
    rng = np.random.default_rng(0)
    trunk = nets.cnn((84, 84, 4), rng, dtype=np.float32)
    x = rng.integers(0, 256, (batch, 84, 84, 4), dtype=np.uint8)  # pixels, as the first layer takes them
    rows = []
    for i, layer in enumerate(trunk.layers):
        out = layer.forward(x)
        dout = rng.standard_normal(out.shape).astype(np.float32)
        shapes = matmul_shapes(layer, x, out)
        mats = [[(rng.standard_normal((m, k), dtype=np.float32), rng.standard_normal((k, n), dtype=np.float32))
                 for m, k, n in part] for part in shapes]  # fmt: skip
        times = {"forward": [], "backward": [], "forward matmul": [], "backward matmul": []}
        for _ in range(repeats):
            times["forward"].append(seconds_per_call(lambda: layer.forward(x), seconds))  # noqa: B023
            times["backward"].append(seconds_per_call(lambda: layer.backward(dout), seconds))  # noqa: B023
            for part, name in zip(mats, ("forward matmul", "backward matmul"), strict=True):
                if part:  # ReLU and Flatten have no product
                    times[name].append(seconds_per_call(lambda: [a @ b for a, b in part], seconds))  # noqa: B023
        flops = [sum(2 * m * k * n for m, k, n in part) for part in shapes] or [0, 0]
        row = {"layer": f"{i} {type(layer).__name__}", "input": list(x.shape)}
        for name, t in times.items():
            row[f"{name} ms"] = float(np.median(t) * 1e3) if t else None
        row["forward gflops"], row["backward gflops"] = flops
        rows.append(row)
        x = out
    return rows


def print_cnn(batch: int, rows: list[dict]) -> None:
    print(f"Nature CNN, batch {batch}, float32: ms per call (GFLOP/s)")
    print(f"{'layer':<12}{'forward':>18}{'np.matmul':>18}{'backward':>18}{'np.matmul':>18}")
    total = dict.fromkeys(("forward ms", "forward matmul ms", "backward ms", "backward matmul ms"), 0.0)
    for r in rows:
        cells = []
        for name in total:
            ms, gflop = r[name], r[name.split()[0] + " gflops"] / 1e9
            total[name] += ms or 0.0
            cells.append("-" if ms is None else f"{ms:.3f} ({gflop / ms * 1e3:.1f})" if gflop else f"{ms:.3f}")
        print(f"{r['layer']:<12}" + "".join(f"{c:>18}" for c in cells))
    print(f"{'total':<12}" + "".join(f"{v:>18.3f}" for v in total.values()))
    for part in ("forward", "backward"):
        share = total[f"{part} matmul ms"] / total[f"{part} ms"]
        print(f"{part}: {share:.0%} of the time in the matrix products, {1 - share:.0%} outside them")
    print()


def print_table(results: list[dict]) -> None:
    head = f"{'env':<20}{'raw steps/s':>12}{'A2C':>10}{'/ raw':>7}{'replay':>10}{'/ raw':>7}{'peak MB':>9}"
    print(f"{head}{'growth MB':>11}")  # growth: from the middle to the end of a replay run
    for r in results:
        print(
            f"{r['env']:<20}{r['raw_sps']:>12,.0f}{r['a2c_sps']:>10,.0f}{r['a2c_ratio']:>7.2f}"
            f"{r['replay_sps']:>10,.0f}{r['replay_ratio']:>7.2f}{r['peak_rss_mb']:>9.0f}{r['rss_growth_mb']:>11.1f}"
        )
    for r in results:
        if r["frames_per_step"] > 1:
            frames = ", ".join(f"{k} {r[f'{k}_sps'] * r['frames_per_step']:,.0f}" for k in ("raw", "a2c", "replay"))
            print(f"{r['env']} frames/s: {frames}")
    for r in results:
        for name in ("a2c", "replay"):
            parts = ", ".join(f"{k} {v:.0%}" for k, v in r[f"{name}_breakdown"].items())
            print(f"{r['env']} {name}: {parts}")
    threads = ", ".join(f"{r['env']} {r['blas_threads']}" for r in results)
    print(f"BLAS kernels: {results[0]['blas_core']}; threads: {threads}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_envs = ["CartPole-v1", "Hopper-v5"] + (["PongNoFrameskip-v4"] if envs.ale_py is not None else [])
    parser.add_argument("--env", nargs="+", default=default_envs, help="environment ids (default: %(default)s)")
    parser.add_argument("--nenvs", type=int, default=16, help="parallel environments")
    parser.add_argument("--nsteps", type=int, default=5, help="steps per update (t_max)")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; each figure is their median")
    parser.add_argument("--seconds", type=float, default=1.5, help="seconds of each measurement")
    parser.add_argument("--json", action="store_true", help="print one JSON object per env instead of a table")
    parser.add_argument("--cnn", action="store_true", help="time the Atari CNN layer by layer against np.matmul")
    parser.error = lambda message: parser.exit(2, f"bench.py: error: {message} (see --help)\n")  # one line
    args = parser.parse_args(argv)
    for name in ("nenvs", "nsteps", "repeats", "seconds"):
        if not 0 < getattr(args, name) < float("inf"):  # not NaN either
            parser.error(f"--{name} must be above 0 and finite, got {getattr(args, name)}")
    try:
        for env_id in args.env:  # every id before the first is timed
            envs.check_env_id(env_id)
    except a2cer.InputError as e:
        parser.error(str(e))
    if args.cnn:
        for batch in (16, 16 * 5):  # acting, learning (16 envs x 5 steps)
            rows = bench_cnn(batch, args.repeats, args.seconds / 5)
            if args.json:
                print(json.dumps({"batch": batch, "layers": rows}), flush=True)
            else:
                print_cnn(batch, rows)
        return 0
    results = []
    for env_id in args.env:
        try:
            result = bench_env(env_id, args.nenvs, args.nsteps, args.repeats, args.seconds)
        except a2cer.InputError as e:  # an env that cannot be made (a package missing)
            print(f"bench.py: error: {e}", file=sys.stderr)
            return 2
        except MemoryError as e:  # --nenvs or --nsteps too large for the RAM, as in a2cer.py
            print(f"bench.py: {e or 'out of memory'}: choose a smaller --nenvs or --nsteps", file=sys.stderr)
            return 1
        results.append(result)
        if args.json:
            print(json.dumps(result), flush=True)
    if not args.json:
        print_table(results)
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, cli.terminate)  # a kill as a Ctrl-C: at the default action each worker's traceback
    try:
        sys.exit(main())
    except KeyboardInterrupt as e:  # one line, no traceback; envs.kill_workers ends the emulator workers at the exit
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the exit hooks short
        sys.exit(cli.interrupted("bench.py", e))
