"""Nothing lost on any path: every check that can fail runs before a file is written or removed.

Each test here failed on the code before its fix: a resume that trained in another folder, --overwrite
that deleted before it checked, tracebacks for unwritable paths, two runs in one folder, a full disk.
"""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from test_reliability import ROOT, assert_one_line_error, cli  # running a2cer.py as a user does

import a2cer
import nets
import runs


def files_of(folder):
    return {p: (folder / p).read_bytes() for p in sorted(os.listdir(folder))}


@pytest.fixture
def run_folder(tmp_path):
    """A finished 400-step CartPole run, made from its own working folder with a relative --logdir."""
    home = tmp_path / "home"
    home.mkdir()
    out = cli("--total-steps", "400", "--logdir", "runs/x", "--quiet", cwd=home)
    assert out.returncode == 0, out.stderr
    return home / "runs" / "x"


def test_resume_dir_resumes_that_folder_from_anywhere(run_folder, tmp_path):
    copy = tmp_path / "elsewhere" / "copy"
    shutil.copytree(run_folder, copy)
    original = files_of(run_folder)
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    out = cli("--resume", str(copy), "--total-steps", "800", "--quiet", cwd=elsewhere)
    assert out.returncode == 0, out.stderr
    assert files_of(run_folder) == original  # the folder the run was first made in is not touched
    assert json.loads((copy / "summary.json").read_text())["steps"] == 800
    assert json.loads((copy / "config.json").read_text())["config"]["logdir"] == str(copy)
    assert os.listdir(elsewhere) == []


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--load", "RANDOM"], "is not an A2CER checkpoint"),
        (["--env", "Blackjack-v1"], "has observation space"),
        (["--load", "RUN/model.npz", "--env", "MountainCar-v0"], "was trained on CartPole-v1"),
    ],
)
def test_overwrite_removes_nothing_when_a_check_fails(run_folder, tmp_path, flags, message):
    (tmp_path / "random.npz").write_bytes(os.urandom(300))
    before = files_of(run_folder)
    flags = [f.replace("RANDOM", str(tmp_path / "random.npz")).replace("RUN", str(run_folder)) for f in flags]
    out = cli("--logdir", str(run_folder), "--overwrite", *flags)
    assert_one_line_error(out, message)
    assert files_of(run_folder) == before


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--logdir", "/proc/a2cer-test"], "cannot write the run folder /proc/a2cer-test"),
        (["--logdir", "/dev/null/run"], "cannot write the run folder /dev/null/run"),
        (["--save", "/proc/a2cer-test/model.npz"], "--save /proc/a2cer-test/model.npz: cannot write"),
        (["--save", "NEW/no/such/folder/model.npz"], "cannot write to"),
    ],
)
def test_unwritable_paths_are_refused_before_training(tmp_path, flags, message):
    flags = [f.replace("NEW", str(tmp_path / "new")) for f in flags]
    start = time.time()
    out = cli(*flags, "--total-steps", "400000")  # would train for many seconds
    assert_one_line_error(out, message)
    assert time.time() - start < 20 and "step" not in out.stdout


def test_record_to_an_unwritable_path_is_refused_before_the_evaluation(run_folder):
    out = cli("--load", str(run_folder / "model.npz"), "--eval", "1", "--record", "/nonexistent/dir/x.gif")
    assert_one_line_error(out, "--record /nonexistent/dir/x.gif: cannot write to /nonexistent/dir")
    assert "mean return" not in out.stdout


def test_record_to_a_file_not_named_gif_is_refused(run_folder, tmp_path):
    out = cli("--load", str(run_folder / "model.npz"), "--eval", "1", "--record", str(tmp_path / "x.png"))
    assert_one_line_error(out, f"--record writes an animated GIF: give a FILE.gif, not {tmp_path / 'x.png'}")
    assert "mean return" not in out.stdout and not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "flag, value", [("--lr", "inf"), ("--ent-coef", "nan"), ("--gamma", "nan"), ("--vf-coef", "inf")]
)
def test_non_finite_values_are_refused_and_nothing_is_written(tmp_path, flag, value):
    out = cli(flag, value, "--logdir", str(tmp_path / "run"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not (tmp_path / "run").exists()


def test_resuming_a_finished_run_keeps_its_summary(run_folder):
    before = files_of(run_folder)
    out = cli("--resume", str(run_folder))
    assert out.returncode == 0, out.stderr
    assert "has finished" in out.stdout
    assert files_of(run_folder) == before  # summary.json (its seconds) and every log as they were


def test_a_smaller_total_is_refused_on_resume(run_folder):
    assert_one_line_error(cli("--resume", str(run_folder), "--total-steps", "200"), "is below the 400 steps")


def test_resume_accepts_a_repeated_unchanged_setting_and_refuses_a_changed_one(run_folder):
    out = cli("--resume", str(run_folder), "--env", "CartPole-v1", "--buffer", "0", "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr
    assert json.loads((run_folder / "summary.json").read_text())["steps"] == 480
    out = cli("--resume", str(run_folder), "--buffer", "4", "--sample", "2")
    assert_one_line_error(out, "--buffer, --sample cannot change (only --log-interval, --quiet")


def test_progress_line_total_eta_and_the_end_message(tmp_path):
    out = cli("--env", "MountainCar-v0", "--total-steps", "100", "--logdir", str(tmp_path / "run"))
    assert out.returncode == 0, out.stderr
    assert "is trained as 160" in out.stdout and "160/160" in out.stdout and "-0s" not in out.stdout
    assert "None" not in out.stdout and "no episode has finished yet" in out.stdout


def test_a_malformed_flag_is_one_line():
    assert_one_line_error(cli("--total-steps", "abc"), "argument --total-steps: invalid int value: 'abc'")


def test_a_second_run_into_a_held_folder_is_refused(tmp_path):
    logdir = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), "--logdir", str(logdir), "--total-steps", "2000000"]
    first = subprocess.Popen([*cmd, "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not (logdir / "monitor.csv").exists() and time.time() < deadline:
            time.sleep(0.1)
        out = cli("--logdir", str(logdir), "--total-steps", "400")
        assert_one_line_error(out, f"is in use by process {first.pid}")
        out = cli("--logdir", str(logdir), "--total-steps", "400", "--overwrite")
        assert_one_line_error(out, f"is in use by process {first.pid}")
    finally:
        first.terminate()
        first.wait(timeout=60)
    assert first.returncode == 128 + 15 and not (logdir / "LOCK").exists()  # released on SIGTERM
    done = json.loads((logdir / "summary.json").read_text())["steps"]
    out = cli("--resume", str(logdir), "--total-steps", str(done + 400), "--quiet")
    assert out.returncode == 0, out.stderr


def test_a_stale_lock_of_a_killed_run_is_taken_over(run_folder):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run_folder / "LOCK").write_text(f"{dead.pid}\n")
    out = cli("--resume", str(run_folder), "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr
    assert not (run_folder / "LOCK").exists()


def test_a_full_disk_names_the_last_good_checkpoint_and_resume_works_after(tmp_path, monkeypatch):
    logdir = tmp_path / "run"
    config = a2cer.preset_config("CartPole-v1", total_steps=4000, save_interval=20, quiet=True, logdir=str(logdir))
    real_savez, calls = np.savez, []

    def savez_until_the_disk_is_full(file, **arrays):
        calls.append(1)
        if len(calls) > 2:  # the third checkpoint (step 2,400) finds no space
            file.write(b"partial")
            raise OSError(28, "No space left on device")
        real_savez(file, **arrays)

    monkeypatch.setattr(nets.np, "savez", savez_until_the_disk_is_full)
    with pytest.raises(OSError, match=r"No space left on device\); the last good checkpoint is .* at step 1,600"):
        a2cer.train(config)
    assert sorted(os.listdir(logdir)) == ["config.json", "model.npz", "monitor.csv", "progress.csv"]  # no .tmp
    monkeypatch.setattr(nets.np, "savez", real_savez)  # space freed
    summary = a2cer.train(a2cer.cli.config_from_dict(a2cer.Config, runs.stored_settings(str(logdir), {}), resume=True))
    assert summary["steps"] == 4000


def test_the_lock_holds_the_pid_from_its_first_moment(tmp_path, monkeypatch):
    # An empty LOCK would look stale to a second run starting at the same instant: the lock is linked
    # into place already written, so a second claim during the first one's is refused.
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    with runs.claim(config):
        assert (tmp_path / "run" / "LOCK").read_text().strip() == str(os.getpid())
        assert sorted(os.listdir(tmp_path / "run")) == ["LOCK"]  # no temporary file left beside it
        with pytest.raises(a2cer.InputError, match=f"is in use by process {os.getpid()}"):
            with runs.claim(config):
                pass
    assert not (tmp_path / "run").exists()  # nothing was written: the folder it made is gone again


def test_closing_the_terminal_checkpoints_and_says_how_to_go_on_even_quiet(tmp_path):
    logdir = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), "--logdir", str(logdir), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (logdir / "monitor.csv").exists() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(1)  # SIGHUP
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 128 + 1
    assert "stopped by SIGHUP" in out and "a2cer.py --resume" in out
    assert json.loads((logdir / "summary.json").read_text())["signal"] == "SIGHUP"
    assert (logdir / "model.npz").exists() and not (logdir / "LOCK").exists()
