"""Bad input, interruptions, resume, divergence: nothing a user did or suffered costs them a run."""

import collections
import json
import multiprocessing
import os
import platform
import signal
import subprocess
import sys
import time
import types

import numpy as np
import procs
import pytest
from test_atari import needs_ale

import a2cer
import nets
import runs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOTAL = 40_000  # CartPole preset: 8 threads x 5 steps = 40 steps an update, so 1,000 updates


def cli(*args, cwd=None, wait=True):
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), *args]
    if not wait:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("runs") / "done"
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=800, quiet=True, logdir=str(logdir)))
    return logdir


def assert_one_line_error(out, message):
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def broken_copies(finished_run, tmp_path):
    good = (finished_run / "model.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(good[: len(good) // 2])
    (tmp_path / "corrupt.npz").write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    return tmp_path


@pytest.mark.parametrize("name", ["truncated", "corrupt", "foreign"])
@pytest.mark.parametrize("mode", ["--load", "--eval"])
def test_unreadable_checkpoints_are_refused(finished_run, tmp_path, name, mode):
    path = str(broken_copies(finished_run, tmp_path) / f"{name}.npz")
    args = ["--load", path, "--eval", "2"] if mode == "--eval" else ["--load", path]
    out = cli(*args, "--logdir", str(tmp_path / "new"))
    assert_one_line_error(out, "is not an A2CER checkpoint")
    assert "pickle" not in out.stderr and "allow_pickle" not in out.stderr  # no numpy internals
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "MountainCar-v0"], "was trained on CartPole-v1, not MountainCar-v0"),
        (["--hidden", "32"], "but this network needs"),
        (["--arch", "shared"], "saved from another network"),
        (["--norm-obs"], "has no obs_rms statistics"),
    ],
)
def test_mismatched_checkpoint_is_refused(finished_run, tmp_path, args, message):
    out = cli("--load", str(finished_run / "model.npz"), *args, "--logdir", str(tmp_path / "new"))
    assert_one_line_error(out, message)
    assert not (tmp_path / "new").exists()


def test_an_unfit_checkpoint_leaves_no_env_worker_process_behind(finished_run, tmp_path):
    config = a2cer.preset_config(
        "CartPole-v1", hidden=(32,), workers=True, load=str(finished_run / "model.npz"), logdir=str(tmp_path / "r")
    )
    with pytest.raises(a2cer.InputError, match="but this network needs") as error:
        a2cer.train(config)
    # The traceback (kept, as a notebook keeps the last one) still references the envs: closed all the same.
    assert error.traceback and multiprocessing.active_children() == []


@pytest.mark.parametrize(
    "args, message",
    [
        (["--temperature", "0", "--buffer", "2", "--sample", "1", "--prioritized"], "--temperature must be positive"),
        (["--lr", "-1"], "--lr must be positive"),
        (["--total-steps", "0"], "--total-steps must be positive"),
        (["--hidden", "64", "0"], "--hidden needs one or more positive sizes"),
        (["--buffer", "-1"], "--buffer must be 0 or more"),
        (["--eval", "0"], "--eval needs 1 or more episodes"),
    ],
)
def test_out_of_range_flags(tmp_path, args, message):
    out = cli(*args, "--logdir", str(tmp_path / "new"))
    assert_one_line_error(out, message)
    assert not (tmp_path / "new").exists()


def test_a_resume_of_a_missing_folder_lists_the_run_folders_beside_it_and_says_when_the_list_is_cut(tmp_path):
    for n in range(9):  # one more than the message lists
        (tmp_path / f"run{n}").mkdir()
        (tmp_path / f"run{n}" / "config.json").write_text("{}")
    with pytest.raises(a2cer.InputError) as e:
        runs.stored_settings(str(tmp_path / "runn"), {})
    assert str(e.value).endswith(f"run folders in {tmp_path}: {', '.join(f'run{n}' for n in range(8))}, ...")
    (tmp_path / "run8" / "config.json").unlink()
    with pytest.raises(a2cer.InputError, match=r"run6, run7$"):  # all of them
        runs.stored_settings(str(tmp_path / "runn"), {})


def test_resume_errors(finished_run, tmp_path):
    assert_one_line_error(cli("--resume", str(tmp_path / "nothing")), "no such folder")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(cli("--resume", str(tmp_path / "empty")), "no readable config.json")
    assert_one_line_error(cli("--resume", str(finished_run), "--nenvs", "4"), "--nenvs cannot change")
    run = tmp_path / "nockpt"
    run.mkdir()
    (run / "config.json").write_text((finished_run / "config.json").read_text())
    cfg = json.loads((run / "config.json").read_text())
    cfg["config"].update(logdir=str(run), save=str(run / "model.npz"))
    (run / "config.json").write_text(json.dumps(cfg))
    assert_one_line_error(cli("--resume", str(run)), ": no checkpoint")


def test_overwrite_replaces_a_run(finished_run, tmp_path):
    logdir = tmp_path / "run"
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, quiet=True, logdir=str(logdir)))
    (logdir / "curves.png").write_bytes(b"the old run's figure")  # plots.py's default output in the folder
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=800, quiet=True, logdir=str(logdir), overwrite=True))
    rows = (logdir / "progress.csv").read_text().splitlines()
    assert json.loads((logdir / "summary.json").read_text())["steps"] == 800
    assert rows[-1].startswith("800,") and len(rows) == 2  # header and the final row, nothing of the old run
    assert not (logdir / "curves.png").exists()  # no figure of the old run beside the new one


@pytest.mark.skipif(runs.blas_core() is None or platform.machine() != "x86_64", reason="needs x86-64 OpenBLAS")
def test_config_names_the_blas_kernels_that_rounded_the_run(tmp_path):
    # Runs repeat bit for bit only on the same kernels (docs/results.md, Repeatability): config.json must name
    # the kernels in use, OPENBLAS_CORETYPE's choice included, so a reader can tell why a seed took other steps.
    for core in ("Sandybridge", "Haswell"):
        logdir = tmp_path / core
        out = subprocess.run(
            [sys.executable, os.path.join(ROOT, "a2cer.py"), "--env", "CartPole-v1", "--total-steps", "40"]
            + ["--quiet", "--logdir", str(logdir)],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "OPENBLAS_CORETYPE": core},
        )
        assert out.returncode == 0, out.stderr
        assert json.loads((logdir / "config.json").read_text())["blas_core"] == core


def test_a_resumed_run_keeps_the_run_information_of_its_earlier_parts(tmp_path, monkeypatch):
    logdir = str(tmp_path / "run")
    monkeypatch.setattr(a2cer, "BLAS_THREADS", "1")  # the count given as a2cer loaded
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, quiet=True, logdir=logdir))
    first = json.loads((tmp_path / "run" / "config.json").read_text())
    for steps, threads in ((800, "2"), (1200, "1")):  # two more parts, one of them with another BLAS count
        monkeypatch.setattr(a2cer, "BLAS_THREADS", threads)
        stored = runs.stored_settings(logdir, {})
        a2cer.train(a2cer.cli.config_from_dict(a2cer.Config, stored, resume=True, total_steps=steps))
    doc = json.loads((tmp_path / "run" / "config.json").read_text())
    parts = [*doc["earlier_parts"], doc]
    assert parts[0] == {k: v for k, v in first.items() if k not in ("config", "preset")}
    assert [p["blas_threads"]["OPENBLAS_NUM_THREADS"] for p in parts] == ["1", "2", "1"]
    assert [p.get("resumed_at_step") for p in parts] == [None, 400, 800]
    (tmp_path / "run" / "config.json").write_text("{")  # from Python a resume needs only the checkpoint
    stored["total_steps"] = 1600
    assert a2cer.train(a2cer.cli.config_from_dict(a2cer.Config, stored, resume=True))["steps"] == 1600
    assert json.loads((tmp_path / "run" / "config.json").read_text())["earlier_parts"] == []


def finish_line(tmp_path, capsys, env, earlier_seconds, signal_name=None):
    """runs.finish for a run of ``env`` with no episode, resumed after ``earlier_seconds``, stopped by
    ``signal_name`` (or not): (summary, the end line; all the lines printed with a signal)."""
    config = a2cer.resolve(a2cer.preset_config(env, logdir=str(tmp_path / env)))
    os.makedirs(config.logdir)
    phases = dict.fromkeys(a2cer.PHASES, 0.0)
    run = types.SimpleNamespace(  # a stop before the last update, if any
        step=40, update=1, n_updates=1 + bool(signal_name), seconds=phases, started=time.time(),
        earlier_seconds=earlier_seconds,
    )  # fmt: skip
    summary = runs.finish(config, run, 0, collections.deque(), a2cer.cli.ProgressLine(40, True), signal_name)
    lines = capsys.readouterr().out.splitlines()
    return summary, lines if signal_name else lines[0]


@pytest.mark.parametrize(
    "env, threads, prefix",
    [("CartPole-v1", "1", ""), ("CartPole-v1", "2", "OPENBLAS_NUM_THREADS=2 "),
     pytest.param("PongNoFrameskip-v4", "2", "", marks=needs_ale),
     pytest.param("PongNoFrameskip-v4", "1", "OPENBLAS_NUM_THREADS=1 ", marks=needs_ale)],
)  # fmt: skip
def test_the_resume_command_names_a_blas_count_only_where_a2cer_would_choose_another(
    tmp_path, capsys, monkeypatch, env, threads, prefix
):
    # The seeds repeat only with the same count; a2cer.py chooses 1, and 2 for Atari, where nothing is given.
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", threads)
    lines = finish_line(tmp_path, capsys, env, 0.0, signal_name="SIGINT")[1]
    hint = [line for line in lines if line.startswith("continue with: ")]
    assert len(hint) == 1 and hint[0].startswith(f"continue with: {prefix}") and hint[0].count("=") == bool(prefix)


@pytest.mark.parametrize(
    "env, threshold",
    [("CartPole-v1", 475.0), ("MountainCar-v0", -120.0), ("Hopper-v5", 1000.0), ("Acrobot-v1", -100.0)],
)
def test_a_run_is_judged_by_the_reports_threshold_else_gymnasiums(tmp_path, capsys, env, threshold):
    # MountainCar's Gymnasium threshold is -110 and Hopper's 3800: docs/results.md and sweep.py use -120 and 1000.
    assert finish_line(tmp_path, capsys, env, 0.0)[0]["threshold"] == threshold


def test_the_end_line_of_a_resumed_run_gives_its_wall_time_over_all_parts(tmp_path, capsys):
    summary, line = finish_line(tmp_path, capsys, "CartPole-v1", 100.0)
    assert summary["seconds"] < 1 and "(100 s)" in line
    summary, line = finish_line(tmp_path, capsys, "Acrobot-v1", float("nan"))  # an older checkpoint: this part's
    assert summary["seconds_total"] is None and "(0 s, this part)" in line


def test_the_plot_hint_names_a_plots_py_that_exists_from_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, logdir="run"))
    hint = [line for line in capsys.readouterr().out.splitlines() if "plot them with" in line][0]
    plots_py = hint.split()[-2]
    assert os.path.isfile(plots_py) and os.path.isabs(plots_py) and hint.endswith(" run")  # not ../../.. from here


def test_progress_rows_keep_step_counts_past_a_million_exact(tmp_path):
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    log = runs.RunLog(config, {})
    stats = dict.fromkeys(runs.PROGRESS_FIELDS, 0.1234567)
    log.row({**stats, "step": 12_345_678, "updates": 1_234_567})
    log.close()
    (row,) = read_csv(tmp_path / "run" / "progress.csv", 1)
    assert row[:3] == ["12345678", "1234567", "0.123457"]  # counters in full, statistics to 6 digits


def read_csv(path, header_lines):
    lines = path.read_text().splitlines()
    return [line.split(",") for line in lines[header_lines:]]


def check_logs_complete(logdir, total, log_interval, nenvs):
    """progress.csv has exactly one row per log interval; monitor.csv no duplicated or impossible rows."""
    steps = [int(r[0]) for r in read_csv(logdir / "progress.csv", 1)]
    per_row = log_interval * 40
    assert steps == list(range(per_row, total + 1, per_row))
    monitor = read_csv(logdir / "monitor.csv", 2)
    ends = [(int(r[4]), int(r[3])) for r in monitor]
    assert ends == sorted(ends) and len(set(ends)) == len(ends)  # in order, no (step, thread) twice
    for thread in range(nenvs):
        lengths = np.array([int(r[1]) for r in monitor if int(r[3]) == thread])
        thread_steps = np.array([int(r[4]) for r in monitor if int(r[3]) == thread])
        assert (np.cumsum(lengths) <= thread_steps / nenvs).all()  # no episode counted twice
    return monitor


def wait_for_rows(path, rows, proc, timeout=120):
    start = time.time()
    while time.time() - start < timeout and proc.poll() is None:
        if path.exists() and len(path.read_text().splitlines()) > rows:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} never got {rows} rows (exit {proc.poll()})")


def test_ctrl_c_with_worker_processes_checkpoints_and_exits_130(tmp_path):
    """Ctrl-C signals the whole process group: the env workers ignore it, the trainer stops cleanly."""
    logdir = tmp_path / "run"
    flags = ["--env", "CartPole-v1", "--workers", "--total-steps", str(TOTAL), "--log-interval", "25"]
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), *flags, "--logdir", str(logdir)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_for_rows(logdir / "progress.csv", 3, proc)
    out, err = procs.ctrl_c(proc, timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "stopped by SIGINT" in out and "Traceback" not in err
    with np.load(logdir / "model.npz") as data:
        assert data["counters"][0] == json.loads((logdir / "summary.json").read_text())["steps"]


def test_a_kill_while_a_run_starts_ends_it_in_one_line_with_its_workers(tmp_path):
    """SIGTERM (twice) before the training loop's handler: the env workers forked, the first reset under way. At the
    default action the run died and each worker printed an EOFError or BrokenPipeError traceback."""
    logdir = tmp_path / "run"
    code = (
        "import runpy, sys, time; import envs; reset = envs.Envs.reset\n"
        "def slow_reset(self):\n    print('resetting', flush=True); time.sleep(30); return reset(self)\n"
        "envs.Envs.reset = slow_reset\n"
        f"sys.argv = ['a2cer.py', '--env', 'CartPole-v1', '--workers', '--logdir', {str(logdir)!r}]\n"
        "runpy.run_path('a2cer.py', run_name='__main__')"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    assert proc.stdout.readline() == "resetting\n"
    out, err = procs.kill(proc, timeout=30, times=2)  # a worker left running would hold stderr open: a timeout
    assert (proc.returncode, err) == (128 + signal.SIGTERM, "a2cer.py: stopped by SIGTERM\n")
    assert not logdir.exists()  # nothing was written: the folder it made is removed again


@pytest.mark.parametrize("kill", [False, True])
def test_ctrl_c_or_a_kill_of_a_sweep_stops_its_runs_checkpointed_in_one_line(tmp_path, kill):
    """A Ctrl-C reaches the sweep and its runs (the process group): exit 130. A kill (SIGTERM to the sweep alone) is
    passed on to its runs: exit 143; at the default action the sweep ended and its runs trained on to their end."""
    cmd = [sys.executable, os.path.join(ROOT, "sweep.py"), "--out", str(tmp_path / "sweep"), "--env", "CartPole-v1",
           "--total-steps", "5000000", "--seeds", "1", "2", "--setting", "--buffer 0"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    runs_dir = tmp_path / "sweep" / "CartPole-v1"
    for seed in (1, 2):
        wait_for_rows(runs_dir / f"buffer_0__seed{seed}" / "progress.csv", 1, proc)  # both training
    out, err = procs.kill(proc, timeout=60, times=3) if kill else procs.ctrl_c(proc, timeout=60)  # 3: no traceback
    name, how = ("SIGTERM", "stopped by SIGTERM") if kill else ("SIGINT", "interrupted")
    assert proc.returncode == 128 + signal.Signals[name] and err.strip().splitlines() == [
        f"sweep.py: {how}; the same command finishes the rest (local runs go on from their checkpoints, Ray runs "
        "start again)"
    ], err
    for seed in (1, 2):
        run = runs_dir / f"buffer_0__seed{seed}"
        summary = json.loads((run / "summary.json").read_text())
        with np.load(run / "model.npz") as data:
            assert summary["signal"] == name and data["counters"][0] == summary["steps"] < 5_000_000


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_interrupt_then_resume(tmp_path, how):
    logdir = tmp_path / "run"
    flags = ["--env", "CartPole-v1", "--buffer", "4", "--sample", "2", "--total-steps", str(TOTAL)]
    flags += ["--log-interval", "25", "--save-interval", "100", "--logdir", str(logdir)]
    proc = cli(*flags, wait=False)
    wait_for_rows(logdir / "progress.csv", 10, proc)  # past the first checkpoint (update 100 = row 4)
    proc.send_signal(how)
    out, err = proc.communicate(timeout=60)
    if how == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM, err
        assert "stopped by SIGTERM" in out and f"--resume {logdir}" in out
        summary = json.loads((logdir / "summary.json").read_text())
        assert summary["interrupted"] and summary["steps"] < TOTAL
        with np.load(logdir / "model.npz") as data:
            assert data["counters"][0] == summary["steps"]  # the checkpoint holds the last update
    else:
        assert proc.returncode == -signal.SIGKILL
    before = (logdir / "monitor.csv").read_text().splitlines()
    with np.load(logdir / "model.npz") as data:
        ckpt_step, ckpt_seconds = int(data["counters"][0]), float(data["seconds"])
    resumed = cli("--resume", str(logdir))
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {logdir} at step {ckpt_step:,}" in resumed.stdout
    assert "(kept by the resume)" in resumed.stdout and "a flag you give wins" not in resumed.stdout  # the preset
    summary = json.loads((logdir / "summary.json").read_text())
    assert summary["steps"] == TOTAL
    # the wall time counts the first part to its checkpoint and the resumed part (not the time in between)
    assert ckpt_seconds > 0 and 0 <= summary["seconds_total"] - summary["seconds"] - ckpt_seconds < 5
    monitor = check_logs_complete(logdir, TOTAL, 25, 8)
    kept = [line for line in before[2:] if int(line.split(",")[4]) <= ckpt_step]
    after = (logdir / "monitor.csv").read_text().splitlines()
    assert after[: 2 + len(kept)] == before[:2] + kept  # the rows up to the checkpoint are untouched
    assert int(monitor[-1][4]) > ckpt_step  # and episodes after it were appended
    ev = cli("--load", str(logdir / "model.npz"), "--eval", "2")
    assert ev.returncode == 0, ev.stderr


def test_divergence_stops_cleanly_and_keeps_the_last_good_checkpoint(tmp_path):
    logdir = tmp_path / "run"
    out = cli("--env", "CartPole-v1", "--lr", "1e30", "--save-interval", "1", "--logdir", str(logdir))
    assert out.returncode == 1, out.stderr
    assert "training diverged at update" in out.stderr and "the last good checkpoint is" in out.stderr
    assert "Traceback" not in out.stderr
    diverged_at = int(out.stderr.split("at update ")[1].split()[0])
    model = nets.ActorCritic(4, "discrete", 2, np.random.default_rng(0), dtype=np.float32)
    runs.read_checkpoint(str(logdir / "model.npz"), model)
    assert all(np.isfinite(p).all() for p in model.params.values())
    with np.load(logdir / "model.npz") as data:
        assert data["counters"][1] < diverged_at
    assert not (logdir / "summary.json").exists()
    assert [p.name for p in logdir.iterdir() if ".tmp" in p.name] == []


def test_nothing_non_finite_is_saved(tmp_path):
    model = nets.ActorCritic(2, "discrete", 2, np.random.default_rng(0))
    model.params["v_head.W"][0, 0] = np.nan
    with pytest.raises(FloatingPointError, match="v_head.W is not finite"):
        runs.write_checkpoint(str(tmp_path / "m.npz"), model, nets.RMSProp(model.params))
    assert list(tmp_path.iterdir()) == []


def test_the_printed_commands_run_as_pasted_with_spaces_in_the_path(tmp_path, monkeypatch, capsys):
    # The plot and continue commands were printed unquoted ("continue with: python a2cer.py --resume my run"),
    # and a2cer.py relative to the repository, not to the folder the user is in.
    logdir = tmp_path / "my runs" / "cart pole"
    monkeypatch.chdir(tmp_path)
    summary = a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, logdir=str(logdir)))
    plot = capsys.readouterr().out.split("plot them with: ")[1].splitlines()[0]
    out = subprocess.run(plot, shell=True, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and (logdir / "curves.png").exists(), out.stderr
    line = runs.cli.command(os.path.join(ROOT, "a2cer.py"), "--resume", str(logdir))
    assert line.endswith(f"--resume '{logdir}'") and summary["steps"] == 400
    out = subprocess.run(line + " --total-steps 480 --quiet", shell=True, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_the_printed_commands_run_as_pasted_for_a_folder_named_like_a_flag(tmp_path, monkeypatch, capsys):
    # "plot them with: python plots.py -dash" and "--resume -dash" read the folder as a flag (exit 2).
    monkeypatch.chdir(tmp_path)
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, logdir="-dash"))
    plot = capsys.readouterr().out.split("plot them with: ")[1].splitlines()[0]
    assert plot.endswith(" ./-dash")
    out = subprocess.run(plot, shell=True, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and (tmp_path / "-dash" / "curves.png").exists(), out.stderr
