"""Nothing lost on any path: every check that can fail runs before a file is written or removed.

Each test here failed on the code before its fix: a resume that trained in another folder, --overwrite
that deleted before it checked, tracebacks for unwritable paths, two runs in one folder, a full disk.
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from test_reliability import ROOT, assert_one_line_error, cli  # running a2cer.py as a user does

import a2cer
import evaluation
import lock
import nets
import plots
import runs


def full_disk_at(monkeypatch, name):
    """``runs.write_atomic`` finding no space for a file whose path ends in ``name``, the others written. -> the
    real one (to put back: space freed)."""
    real = runs.write_atomic

    def write(path, content):
        if path.endswith(name):
            raise OSError(28, "No space left on device", path)
        real(path, content)

    monkeypatch.setattr(runs, "write_atomic", write)
    return real


def resume_refused_with_an_edited_checkpoint(run, edited, message):
    """Write ``run``'s model.npz again as ``edited(its arrays)`` (by hand, as it were); its --resume is then one
    line with ``message``, and nothing in the folder changes."""
    with np.load(run / "model.npz") as data:
        arrays = edited(dict(data))
    np.savez(run / "model.npz", **arrays)
    before = files_of(run)
    assert_one_line_error(cli("--resume", str(run), "--total-steps", "800"), message)
    assert files_of(run) == before


def files_of(folder):
    return {p: (folder / p).read_bytes() for p in sorted(os.listdir(folder))}


def run_from(folder, logdir, save, *flags):
    """A 400-step CartPole run made from ``folder`` with a relative --logdir and --save (the save's folder made)."""
    (folder / save).parent.mkdir(parents=True, exist_ok=True)
    out = cli("--total-steps", "400", "--logdir", logdir, "--save", save, "--quiet", *flags, cwd=folder)
    assert out.returncode == 0, out.stderr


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
        (["--save", f"TMP/{'m' * 246}.npz"], "(File name too long)"),  # its temporary file's name: found at the end
    ],
)
def test_unwritable_paths_are_refused_before_training(tmp_path, flags, message):
    flags = [f.replace("NEW", str(tmp_path / "new")).replace("TMP", str(tmp_path)) for f in flags]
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


@pytest.mark.parametrize("outside", [False, True])
def test_a_ctrl_c_just_after_a_lock_is_taken_leaves_the_folder_free(tmp_path, monkeypatch, outside):
    """In a Python session a Ctrl-C that landed between lock.take and claim's record of the lock left the folder (or
    the checkpoint) locked by the session itself until it ended: every later run there was refused."""
    take, taken = lock.take, []

    def take_then_ctrl_c(path):
        taken.append(take(path))
        if path.endswith(".lock" if outside else "LOCK"):
            raise KeyboardInterrupt  # as if the Ctrl-C came in the next bytecode
        return taken[-1]

    (tmp_path / "elsewhere").mkdir()
    save = str(tmp_path / "elsewhere" / "model.npz") if outside else ""
    config = a2cer.preset_config("CartPole-v1", total_steps=80, quiet=True, logdir=str(tmp_path / "run"), save=save)
    monkeypatch.setattr(lock, "take", take_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        a2cer.train(config)
    monkeypatch.setattr(lock, "take", take)
    assert taken and not any(fd in lock.HELD for fd in taken) and not (tmp_path / "run").exists()
    assert a2cer.train(config)["steps"] == 80  # the folder and the checkpoint are free


def test_a_stale_lock_of_a_killed_run_is_taken_over(run_folder):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run_folder / "LOCK").write_text(f"{dead.pid}\n")
    out = cli("--resume", str(run_folder), "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr
    assert not (run_folder / "LOCK").exists()


def test_the_temporary_files_of_a_killed_run_are_removed_when_it_goes_on(run_folder, tmp_path):
    # kill -9 while a checkpoint (or config.json) was being written leaves its temporary file, as large as a checkpoint
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    left = [run_folder / f"model.npz.tmp{dead.pid}", run_folder / f"config.json.tmp{dead.pid}"]
    kept = [run_folder / f"model.npz.tmp{os.getppid()}", run_folder / "model.npz.tmp.old"]  # a live process's; not ours
    for path in left + kept:
        path.write_bytes(b"partial")
    out = cli("--resume", str(run_folder), "--total-steps", "40")  # refused: below the steps done
    assert out.returncode == 2 and all(p.exists() for p in left + kept)  # every check runs before a removal
    out = cli("--resume", str(run_folder), "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr
    assert [p.exists() for p in left + kept] == [False, False, True, True]


def test_temporary_files_beside_a_save_outside_the_run_folder_are_left(tmp_path):
    (tmp_path / "shared").mkdir()
    theirs = tmp_path / "shared" / "model.npz.tmp999999999"  # no such process, but maybe a user's own file
    theirs.write_bytes(b"mine")
    run_from(tmp_path, "run", "shared/model.npz")
    assert theirs.read_bytes() == b"mine"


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


def test_the_lock_is_the_kernels_and_holds_the_pid(tmp_path):
    # A second claim, from another open file as another process makes, is refused while the first one holds.
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    with lock.claim(config):
        assert (tmp_path / "run" / "LOCK").read_text().strip() == str(os.getpid())
        assert sorted(os.listdir(tmp_path / "run")) == ["LOCK"]  # no temporary file left beside it
        assert lock.is_locked(str(tmp_path / "run" / "LOCK"))
        with pytest.raises(a2cer.InputError, match=f"is in use by process {os.getpid()}"):
            with lock.claim(config):
                pass
    assert not (tmp_path / "run").exists()  # nothing was written: the folder it made is gone again


def test_a_stale_lock_whose_pid_is_now_another_live_process_is_taken_over(run_folder):
    # A killed run's LOCK keeps its pid, which the system may give to another process (after a reboot, say):
    # the lock is the kernel's and ended with the run, so the folder is free whoever has that pid now.
    (run_folder / "LOCK").write_text(f"{os.getppid()}\n")
    out = cli("--resume", str(run_folder), "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr
    assert not (run_folder / "LOCK").exists()


def test_a_held_folder_is_refused_whatever_its_lock_file_reads(tmp_path):
    # Two runs finding one stale LOCK both read a dead pid; the first takes the folder, and the second, on what
    # it read, would take it too (it did when the pid in the file was the lock): the held lock refuses it.
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    with lock.claim(config):
        (tmp_path / "run" / "LOCK").write_text("999999999\n")  # no such process
        with pytest.raises(a2cer.InputError, match="is in use by"):
            with lock.claim(config):
                pass
        assert lock.is_locked(str(tmp_path / "run" / "LOCK"))


def test_closing_the_terminal_checkpoints_and_says_how_to_go_on_even_quiet(tmp_path):
    logdir = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), "--logdir", str(logdir), "--quiet"]
    two_threads = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}  # the resume must run with them too (Seeds repeat)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=two_threads)
    deadline = time.time() + 60
    while not (logdir / "monitor.csv").exists() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(1)  # SIGHUP
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 128 + 1
    assert (
        "stopped by SIGHUP" in out and "\ncontinue with: OPENBLAS_NUM_THREADS=2 " in out and "a2cer.py --resume" in out
    )
    assert json.loads((logdir / "summary.json").read_text())["signal"] == "SIGHUP"
    assert (logdir / "model.npz").exists() and not (logdir / "LOCK").exists()


# From an adversarial review: each of these failed on the code before its fix.


def test_resume_accepts_a_repeated_no_overwrite(run_folder):
    out = cli("--resume", str(run_folder), "--no-overwrite", "--total-steps", "480", "--quiet")
    assert out.returncode == 0, out.stderr  # was a TypeError traceback (overwrite given twice)


@pytest.mark.parametrize("target", ["sub", "config.json", "progress.csv", "LOCK"])
def test_save_as_a_folder_or_a_file_of_the_run_is_refused_and_overwrite_removes_nothing(run_folder, target):
    before = files_of(run_folder)
    (run_folder / "sub").mkdir()
    out = cli("--total-steps", "400", "--logdir", str(run_folder), "--save", str(run_folder / target), "--overwrite")
    message = "is a folder: name a file" if target == "sub" else "is one of the run's own files"
    assert_one_line_error(out, message)
    (run_folder / "sub").rmdir()
    assert files_of(run_folder) == before


@pytest.mark.parametrize(
    "flags, name",
    [
        (["--overwrite"], "summary.json"),  # --overwrite removed the other files, then failed
        (["--resume", "RUN", "--total-steps", "800"], "summary.json"),  # a resume trained first
        (["--overwrite"], "curves.png"),  # plots.py's figure, which --overwrite removes last (a resume leaves it)
    ],
)
def test_a_folder_where_the_run_writes_a_file_is_refused_before_anything_is_removed_or_trained(run_folder, flags, name):
    (run_folder / name).unlink(missing_ok=True)
    (run_folder / name).mkdir()
    files = lambda: {p: (run_folder / p).read_bytes() for p in os.listdir(run_folder) if p != name}  # noqa: E731
    before = files()
    flags = [str(run_folder) if f == "RUN" else f for f in flags]
    out = cli("--total-steps", "400", "--logdir", str(run_folder), *flags)
    assert_one_line_error(out, f"{run_folder / name} is a folder, where the run writes a file")
    assert files() == before and (run_folder / name).is_dir() and "step" not in out.stdout


def test_save_into_the_folder_of_another_run_is_refused(run_folder, tmp_path):
    before = files_of(run_folder)
    out = cli(
        "--total-steps", "400", "--logdir", str(tmp_path / "z"), "--save", str(run_folder / "model.npz"), "--overwrite"
    )
    assert_one_line_error(out, "is in the folder of another run")
    assert files_of(run_folder) == before and not (tmp_path / "z").exists()


def test_overwrite_keeps_another_runs_checkpoint_and_resume_refuses_one_written_over(tmp_path):
    shared = str(tmp_path / "shared.npz")
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "a"), "--save", shared, "--quiet")
    assert out.returncode == 0, out.stderr
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "b"), "--save", shared, "--overwrite")
    assert_one_line_error(out, f"--save {shared} is the checkpoint of the run in {tmp_path / 'a'}")
    out = cli("--total-steps", "400", "--seed", "2", "--logdir", str(tmp_path / "b"), "--quiet")
    assert out.returncode == 0, out.stderr
    shutil.copy(tmp_path / "b" / "model.npz", shared)  # as two runs started at once with one --save leave it
    before = files_of(tmp_path / "a")
    out = cli("--resume", str(tmp_path / "a"), "--total-steps", "800")
    assert_one_line_error(out, f"{shared} is another run's (seed: 2, here 1)")
    assert files_of(tmp_path / "a") == before


def test_a_relative_save_outside_the_folder_is_found_from_another_working_folder(tmp_path):
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    elsewhere.mkdir()
    run_from(home, "runs/x", "models/m.npz")
    out = cli("--resume", str(home / "runs" / "x"), "--total-steps", "800", "--quiet", cwd=elsewhere)
    assert out.returncode == 0, out.stderr
    assert runs.read_checkpoint_config(str(home / "models" / "m.npz"))["total_steps"] == 800
    assert os.listdir(elsewhere) == []


@pytest.mark.parametrize("broken", ["progress.csv", "monitor.csv"])
def test_a_resume_refused_for_a_broken_log_writes_nothing(run_folder, broken):
    (run_folder / broken).write_text("not,a,log\n")
    before = files_of(run_folder)
    out = cli("--resume", str(run_folder), "--total-steps", "800")
    assert_one_line_error(out, f"{broken} is missing or malformed")
    assert files_of(run_folder) == before  # config.json gained no resumed part, the other log kept its rows


def test_plots_and_resume_drop_a_row_cut_short_by_a_full_disk(run_folder):
    monitor = run_folder / "monitor.csv"
    rows = monitor.read_text().splitlines()
    steps, returns = plots.read_monitor(str(run_folder))
    cut = "14,14,0.480,6,144"  # a row whose step (14,368, say) lost its last digits: five fields still
    for torn in (rows[-1][: len(rows[-1]) // 2], cut):  # no newline: a torn row, read as if it were not there
        monitor.write_text("\n".join(rows) + "\n" + torn)
        np.testing.assert_array_equal(np.stack(plots.read_monitor(str(run_folder))), np.stack([steps, returns]))
    out = cli("--resume", str(run_folder), "--total-steps", "800", "--quiet")
    assert out.returncode == 0, out.stderr
    lines = monitor.read_text().splitlines()
    assert lines[: len(rows)] == rows and all(len(line.split(",")) == 5 for line in lines[1:])


def test_a_log_that_cannot_be_written_names_the_last_good_checkpoint(run_folder):
    config = a2cer.cli.config_from_dict(a2cer.Config, runs.stored_settings(str(run_folder), {}), resume=True)
    log = runs.RunLog(config, {}, resume_step=400)

    class FullDisk:
        name = str(run_folder / "monitor.csv")

        def write(self, text):
            raise OSError(28, "No space left on device")

        def close(self):
            pass

    log.monitor.close()
    log.monitor = FullDisk()
    with pytest.raises(OSError, match=r"monitor.csv \(No space left on device\); the last good checkpoint is .* 400"):
        log.episodes([(21.0, 21, 0, 420)])
    log.close()


@pytest.mark.parametrize("kind", ["symlink", "hard link", "dangling symlink"])
def test_a_lock_that_is_a_link_is_refused_and_its_target_kept(run_folder, tmp_path, kind):
    # The run writes its pid into its LOCK: through a link that was another file's content (here its own checkpoint).
    target = run_folder / "model.npz" if kind != "dangling symlink" else tmp_path / "nowhere"
    before = target.read_bytes() if target.exists() else None
    (os.link if kind == "hard link" else os.symlink)(target, run_folder / "LOCK")
    assert_one_line_error(cli("--resume", str(run_folder), "--total-steps", "480"), "is not a run's lock")
    assert (target.read_bytes() if target.exists() else None) == before


def test_a_stale_read_only_lock_is_taken_over(run_folder):
    (run_folder / "LOCK").write_text("999999999\n")
    # Read-only, as another user's file is to this one; root ignores the mode, so opening it to write is refused by hand
    (run_folder / "LOCK").chmod(0o444)
    real_open = os.open

    def refuse_writing_the_lock(path, flags, *args):
        if str(path).endswith("LOCK") and flags & os.O_RDWR and os.path.exists(path):
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    config = a2cer.cli.config_from_dict(a2cer.Config, runs.stored_settings(str(run_folder), {}), resume=True)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(lock.os, "open", refuse_writing_the_lock)
        with lock.claim(a2cer.resolve(config)):
            assert (run_folder / "LOCK").read_text() == f"{os.getpid()}\n"


def test_a_run_s_lock_ends_with_it_not_with_its_forked_workers(tmp_path):
    # Atari's env workers are forked after the claim: a worker that hangs must not keep a killed run's lock.
    logdir = tmp_path / "run"
    script = f"""
import os, sys, time
sys.path.insert(0, {ROOT!r})
import a2cer, lock
config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir={str(logdir)!r}))
with lock.claim(config):
    worker = os.fork()
    if worker == 0:
        time.sleep(60)
        os._exit(0)
    print(worker, flush=True)
    time.sleep(60)
"""
    run = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    worker = int(run.stdout.readline())
    try:
        assert lock.is_locked(str(logdir / "LOCK"))
        run.kill()  # kill -9: the worker lives on
        run.wait(timeout=60)
        os.kill(worker, 0)  # the worker is alive (it would raise ProcessLookupError if not)
        assert not lock.is_locked(str(logdir / "LOCK"))
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(worker, signal.SIGKILL)


def test_a_lock_being_removed_is_not_taken_for_a_link(tmp_path):
    # A LOCK that its run removes as another looks at it has no link left: "not a run's LOCK: remove it" there
    # would tell the user to remove the lock of the run that takes the folder next.
    fd = os.open(tmp_path / "LOCK", os.O_RDWR | os.O_CREAT)
    os.remove(tmp_path / "LOCK")
    assert os.fstat(fd).st_nlink == 0 and not lock.is_not_a_lock(os.fstat(fd))
    os.close(fd)
    os.link(__file__, tmp_path / "hard")
    assert lock.is_not_a_lock(os.stat(tmp_path / "hard")) and lock.is_not_a_lock(os.stat(tmp_path))


@pytest.mark.parametrize(
    "refused, message",
    [
        ("create", "cannot write the run folder .*: Permission denied"),  # a read-only folder
        ("read", "LOCK is another user's and cannot be read: if no run of theirs uses the folder, remove it"),
        ("flock", "is on a file system without file locks \\(No locks available\\): choose a --logdir"),
    ],
)
def test_a_lock_that_cannot_be_made_read_or_locked_says_why_and_leaves_nothing(tmp_path, refused, message):
    real_open, real_flock = os.open, lock.fcntl.flock
    logdir = tmp_path / "a" / "b"
    if refused == "read":
        logdir.mkdir(parents=True)
        (logdir / "LOCK").write_text("1234\n")

    def open_refused(path, flags, *args):  # as to a user who is not root
        if str(path).endswith("LOCK") and (refused == "read" or flags & os.O_CREAT and not os.path.exists(path)):
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    def no_locks(fd, operation):
        raise OSError(37, "No locks available")  # ENOLCK: a network file system without them

    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(logdir)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(lock.os, "open", open_refused if refused != "flock" else real_open)
        patch.setattr(lock.fcntl, "flock", no_locks if refused == "flock" else real_flock)
        with pytest.raises(a2cer.InputError, match=message):
            with lock.claim(config):
                pass
    assert os.listdir(tmp_path) == ([] if refused != "read" else ["a"])  # the folders it made are gone again


def test_a_stale_read_only_lock_that_may_not_be_removed_says_so(tmp_path, monkeypatch):
    # Another user's stale LOCK in a sticky folder (/tmp): replacing it is not permitted, and that is the message
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "LOCK").write_text("999999999\n")
    real_open, real_remove = os.open, os.remove

    def read_only(path, flags, *args):
        if str(path).endswith("LOCK") and flags & os.O_RDWR:
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    def sticky(path, *args, **kwargs):
        if str(path).endswith("LOCK"):
            raise PermissionError(1, "Operation not permitted")
        return real_remove(path, *args, **kwargs)

    monkeypatch.setattr(lock.os, "open", read_only)
    monkeypatch.setattr(lock.os, "remove", sticky)
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    with pytest.raises(a2cer.InputError, match="cannot write the run folder .*: Operation not permitted"):
        with lock.claim(config):
            pass


def test_a_forked_child_releasing_the_lock_leaves_it_and_the_childs_files_alone(tmp_path):
    # The lock's copy in a forked child is closed at the fork; its number may be another file's by the time the
    # child returns through the claim's cleanup (a worker that does not end with os._exit).
    path = str(tmp_path / "LOCK")
    fd = lock.take(path)
    child = os.fork()
    if child == 0:
        code = 1
        try:
            other = os.open(os.devnull, os.O_RDONLY)
            lock.release(fd, path)
            os.fstat(other)
            code = 0 if os.path.exists(path) else 2
        finally:
            os._exit(code)
    _, status = os.waitpid(child, 0)
    assert os.waitstatus_to_exitcode(status) == 0 and lock.is_locked(path)
    lock.release(fd, path)
    assert not os.path.exists(path)


def test_a_fifo_named_lock_beside_a_save_does_not_hang_the_check(tmp_path):
    (tmp_path / "other").mkdir()
    os.mkfifo(tmp_path / "other" / "LOCK")
    assert not lock.is_locked(str(tmp_path / "other" / "LOCK"))


def test_a_lock_gone_or_taken_over_mid_run_is_left_alone(tmp_path):
    config = a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / "run")))
    with lock.claim(config):
        os.remove(tmp_path / "run" / "LOCK")  # removed by hand: the run still ends as it would
    with lock.claim(config):
        os.remove(tmp_path / "run" / "LOCK")
        (tmp_path / "run" / "LOCK").write_text("1\n")  # another LOCK in its place, another run's
    assert (tmp_path / "run" / "LOCK").read_text() == "1\n"


@pytest.mark.parametrize(
    "command, message",
    [
        (["a2cer.py", "--seed", "-5"], "--seed must be 0 or more, got -5"),
        (["a2cer.py", "--load", "MODEL", "--eval", "1", "--record", "FOLDER"], "is a folder: name a file"),
        (["a2cer.py", "--load", "MODEL", "--eval", "1", "--record", ".gif"], "give a FILE.gif"),  # after the episodes
        (["a2cer.py", "--load", "MODEL", "--eval", "1", "--seed", "-1"], "--seed must be 0 or more"),  # a ValueError
        (["sweep.py", "--out", "OUT", "--env", "CartPole-v1", "--total-steps", "400", "--setting", "--buffer '5"],
         "cannot split"),
        (["plots.py", "RUN", "-o", "curves.csv"], "give a .png, .pdf, .svg or .jpg file"),
        (["plots.py", "RUN", "-o", "NOFOLDER/curves.png"], "its folder does not exist"),
        (["plots.py", "RUN", "-o", "/proc/curves.png"], "cannot write /proc/curves.png"),  # found after drawing
        (["plots.py", "NORUN"], "none/run: no such folder"),  # not "cannot write none/run/curves.png"
        (["bench.py", "--nenvs", "0"], "--nenvs must be above 0"),  # ZeroDivisionError
        (["sweep.py", "--out", "OUT", "--env", "CartPole-v1", "--setting=--buffer=0", "--total-steps", "400",
          "--window", "0"], "--window must be at least 1, got 0"),  # an IndexError once every run had trained
        (["bench.py", "--repeats", "0"], "--repeats must be above 0"),  # IndexError
        (["bench.py", "--env", "CartPole-v1", "Foo-v1", "--json"], "unknown environment id 'Foo-v1'"),  # timed CartPole
    ],
)  # fmt: skip
def test_more_bad_input_is_one_line(run_folder, tmp_path, command, message):
    (tmp_path / "folder.gif").mkdir()
    names = {"MODEL": run_folder / "model.npz", "FOLDER": tmp_path / "folder.gif", "OUT": tmp_path / "sweep"}
    names.update(RUN=run_folder, NOFOLDER=tmp_path / "none", NORUN=tmp_path / "none" / "run")
    args = [str(names.get(a, a)) if a in names else a for a in command[1:]]
    out = subprocess.run([sys.executable, os.path.join(ROOT, command[0]), *args], capture_output=True, text=True)
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert message in out.stderr and "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert out.stdout == ""  # nothing done (bench.py: no env timed)
    assert not (tmp_path / "sweep").exists() and sorted(os.listdir(tmp_path)) == ["folder.gif", "home"]


def test_too_many_envs_for_the_memory_is_one_line_and_writes_nothing(tmp_path):
    # 10^12 CartPoles need terabytes: NumPy's MemoryError at the first array, before the folder holds anything
    out = cli("--nenvs", str(10**12), "--total-steps", "400", "--logdir", str(tmp_path / "run"))
    assert out.returncode == 1, (out.returncode, out.stderr)
    assert "Unable to allocate" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_ctrl_c_before_training_starts_is_one_line(tmp_path, monkeypatch, capsys):
    # The stop handlers are set when the loop starts; a Ctrl-C before (Atari's workers starting, a large checkpoint
    # loading) is a KeyboardInterrupt, which the claim's cleanup undoes: one line, the exit code of a Ctrl-C.
    def interrupted(config):
        raise KeyboardInterrupt

    monkeypatch.setattr(a2cer, "start_run", interrupted)
    try:
        code = a2cer.main(["--logdir", str(tmp_path / "run"), "--total-steps", "400", "--quiet"])
    except KeyboardInterrupt:
        code = None
    assert code == 130 and capsys.readouterr().err == "a2cer.py: interrupted\n"
    assert not (tmp_path / "run").exists()


def test_a_figure_or_gif_that_cannot_be_written_leaves_no_partial_file(run_folder, tmp_path, monkeypatch):
    import matplotlib.animation

    def full_disk(path):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError(28, "No space left on device")

    fig = plots.pyplot().figure()
    monkeypatch.setattr(fig, "savefig", full_disk)
    with pytest.raises(OSError, match="No space left"):
        plots.save_figure(fig, str(tmp_path / "curves.png"))
    monkeypatch.setattr(matplotlib.animation.PillowWriter, "finish", lambda self: full_disk(self.outfile))
    _, envs, model = a2cer.load_policy(str(run_folder / "model.npz"), 1, seed=1)
    with pytest.raises(OSError, match="No space left"):
        evaluation.record_gif(envs, model, False, str(tmp_path / "x.gif"), 1)
    assert sorted(os.listdir(tmp_path)) == ["home"]  # neither the figure nor the GIF left a .tmp file


def test_a_logdir_that_is_a_file_and_a_save_that_exists_say_so(tmp_path):
    (tmp_path / "afile").write_text("x")
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "afile"))
    assert_one_line_error(
        out, f"--logdir {tmp_path / 'afile'} is a file, not a folder"
    )  # was "just taken by another run"
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "new"), "--save", str(tmp_path / "afile"))
    assert_one_line_error(out, f"--save {tmp_path / 'afile'} exists already")  # was "{logdir} already holds a run"
    assert (tmp_path / "afile").read_text() == "x" and sorted(os.listdir(tmp_path)) == ["afile"]


# From a re-test of those fixes.


def test_resume_accepts_the_stored_save_and_overwrite_given_again(tmp_path):
    home = tmp_path / "home"
    run_from(home, "k", "models/k.npz", "--overwrite")
    for extra in (["--save", "models/k.npz"], ["--no-overwrite"], ["--save", str(home / "models" / "k.npz")]):
        out = cli("--resume", "k", "--total-steps", "800", *extra, "--quiet", cwd=home)
        assert out.returncode == 0, (extra, out.stderr)  # a repeated --save, or no --overwrite, changes nothing
    out = cli("--resume", "k", "--total-steps", "800", "--save", "models/other.npz", cwd=home)
    assert_one_line_error(out, "--save cannot change")


def test_another_runs_checkpoint_is_known_from_any_working_folder(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    two.mkdir()
    run_from(one, "a", "x/m.npz")
    before = (one / "x" / "m.npz").read_bytes()
    out = cli("--total-steps", "400", "--logdir", "a", "--save", str(one / "x" / "m.npz"), "--overwrite", cwd=two)
    assert_one_line_error(out, f"is the checkpoint of the run in {one / 'a'}")  # its "a" is not this "a"
    assert (one / "x" / "m.npz").read_bytes() == before


def test_a_resume_that_cannot_rewrite_its_logs_keeps_config_json(run_folder, monkeypatch):
    config = a2cer.cli.config_from_dict(a2cer.Config, runs.stored_settings(str(run_folder), {}), resume=True)
    before = files_of(run_folder)
    full_disk_at(monkeypatch, "monitor.csv")
    with pytest.raises(OSError, match=r"monitor.csv \(No space left on device\); the last good checkpoint is .* 400"):
        runs.RunLog(config, {}, resume_step=400)
    assert files_of(run_folder) == before  # config.json gained no phantom part


def test_a_logdir_file_with_a_slash_and_a_plot_into_a_folder_say_so(run_folder, tmp_path):
    (tmp_path / "afile").write_text("x")
    out = cli("--total-steps", "400", "--logdir", f"{tmp_path / 'afile'}/")
    assert_one_line_error(out, "is a file, not a folder")
    (tmp_path / "pd.png").mkdir()
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "plots.py"), str(run_folder), "-o", str(tmp_path / "pd.png")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2 and "is a folder: name a file in it" in out.stderr and "Traceback" not in out.stderr


def test_resume_from_elsewhere_with_a_repeated_logdir_and_a_copy_sharing_a_checkpoint(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    run_from(one, "runs/r", "models/r.npz")
    run_from(two, "runs/r", "runs/r/model.npz", "--seed", "7")
    theirs = files_of(two / "runs" / "r")
    out = cli("--resume", str(one / "runs" / "r"), "--logdir", "runs/r", "--total-steps", "800", cwd=two)
    assert_one_line_error(out, "--logdir cannot change")  # "runs/r" names another folder from here
    assert files_of(two / "runs" / "r") == theirs
    shutil.copytree(one / "runs" / "r", tmp_path / "copy")
    checkpoint = (one / "models" / "r.npz").read_bytes()
    out = cli("--resume", str(tmp_path / "copy"), "--total-steps", "800")
    assert_one_line_error(out, f"models/r.npz is the checkpoint of {one / 'runs' / 'r'}: resume that run")
    assert (one / "models" / "r.npz").read_bytes() == checkpoint


def test_a_second_signal_while_the_run_ends_still_writes_its_summary(tmp_path):
    # The signal handlers were restored (and the LOCK released) before summary.json was written: a second Ctrl-C
    # or SIGTERM in that moment killed the process with no summary and a stray summary.json.tmp file.
    script = f"""
import os, signal, sys
sys.path.insert(0, {ROOT!r})
import a2cer, runs
real_finish = runs.finish
def finish(*args, **kwargs):
    assert os.path.exists(os.path.join({str(tmp_path / "run")!r}, "LOCK"))  # still held
    os.kill(os.getpid(), signal.SIGTERM)
    return real_finish(*args, **kwargs)
runs.finish = finish
summary = a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400, quiet=True, logdir={str(tmp_path / "run")!r}))
print("steps", summary["steps"])
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "steps 400", (out.returncode, out.stderr)
    assert sorted(os.listdir(tmp_path / "run")) == [
        "config.json",
        "model.npz",
        "monitor.csv",
        "progress.csv",
        "summary.json",
    ]


def test_overwrite_of_a_folder_holding_another_runs_checkpoint_is_refused_but_a_copys_is_replaced(tmp_path):
    # check_save took a checkpoint in the run's own folder for its own: --overwrite deleted the outside --save of a
    # run elsewhere, which could not be resumed after.
    run_from(tmp_path, "a", "f2/model.npz")
    theirs = files_of(tmp_path / "f2")
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "f2"), "--overwrite")
    message = f"--save {tmp_path / 'f2' / 'model.npz'} is the checkpoint of the run in {tmp_path / 'a'}"
    assert_one_line_error(out, message + ": choose another --logdir")  # the folder's own checkpoint: no --save given
    assert files_of(tmp_path / "f2") == theirs
    out = cli("--resume", str(tmp_path / "a"), "--total-steps", "800", "--quiet")
    assert out.returncode == 0, out.stderr
    run_from(tmp_path, "b", "b/model.npz")
    shutil.copytree(tmp_path / "b", tmp_path / "copy")  # its checkpoint names b as its writer, whose own is b's
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "copy"), "--overwrite", "--quiet")
    assert out.returncode == 0, out.stderr


def claim_config(tmp_path, logdir, save=""):
    return a2cer.resolve(a2cer.preset_config("CartPole-v1", logdir=str(tmp_path / logdir), save=save, quiet=True))


def test_a_save_outside_the_folder_is_held_by_its_run_against_a_second(tmp_path):
    # Two runs started at once with one outside --save both passed the checks (the file did not exist yet) and
    # wrote over each other's checkpoint; so could a run whose folder holds it.
    shared = str(tmp_path / "f" / "model.npz")
    (tmp_path / "f").mkdir()
    with lock.claim(claim_config(tmp_path, "a", shared)):
        assert lock.is_locked(shared + ".lock")
        for second in (claim_config(tmp_path, "b", shared), claim_config(tmp_path, "f")):  # the --save, its folder
            with pytest.raises(a2cer.InputError, match=f"--save {shared} is in use by process {os.getpid()}, a run"):
                with lock.claim(second):
                    pass
    assert sorted(os.listdir(tmp_path / "f")) == []  # the lock is gone with its run
    with lock.claim(claim_config(tmp_path, "b", shared)):
        pass


def test_a_stop_in_the_last_update_is_a_finished_run(tmp_path):
    # A SIGTERM during the last update (or the last checkpoint) marked the finished run as stopped: exit 143, and
    # every --resume after it said "has finished" and exited 143 again, so sweep.py counted it as failed.
    script = f"""
import os, signal, sys
sys.path.insert(0, {ROOT!r})
import a2cer
real_update = a2cer.update_once
def update_once(run):
    if run.update + 1 == run.n_updates:
        os.kill(os.getpid(), signal.SIGTERM)
    return real_update(run)
a2cer.update_once = update_once
sys.exit(a2cer.main(["--total-steps", "400", "--quiet", "--logdir", {str(tmp_path / "run")!r}]))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stdout, out.stderr)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert (summary["steps"], summary["interrupted"], summary["signal"]) == (400, False, None)


@pytest.mark.parametrize("left", ["an earlier part's summary", "a stop's summary"])
def test_resume_of_a_run_whose_summary_is_not_its_last_steps_writes_that_summary(run_folder, left):
    # A kill after an extension's last checkpoint left the first part's summary.json: --resume trusted it ("has
    # finished: 400 steps"), wrote nothing and exited 0, and a sweep ran the job again each time.
    out = cli("--resume", str(run_folder), "--total-steps", "800", "--quiet")
    assert out.returncode == 0, out.stderr
    summary = json.loads((run_folder / "summary.json").read_text())
    stale = {**summary, "steps": 400} if left == "an earlier part's summary" else {**summary, "interrupted": True}
    (run_folder / "summary.json").write_text(
        json.dumps({**stale, "signal": "SIGINT" if stale["steps"] == 800 else None})
    )
    out = cli("--resume", str(run_folder), "--total-steps", "800")
    assert out.returncode == 0 and "has finished" not in out.stdout, (out.stdout, out.stderr)
    summary = json.loads((run_folder / "summary.json").read_text())
    assert (summary["steps"], summary["interrupted"]) == (800, False)
    out = cli("--resume", str(run_folder), "--total-steps", "800")
    assert out.returncode == 0 and "has finished: 800 steps" in out.stdout


def test_plots_says_in_one_line_what_it_cannot_read_or_write(run_folder, tmp_path, monkeypatch, capsys):
    # A binary monitor.csv was a UnicodeDecodeError, a full disk an OSError traceback, --window 1e20 an OverflowError.
    import matplotlib.figure

    shutil.copytree(run_folder, tmp_path / "binary")
    (tmp_path / "binary" / "monitor.csv").write_bytes(b"\xff\xfe")
    assert plots.main([str(tmp_path / "binary")]) == 2
    assert "malformed monitor.csv" in capsys.readouterr().err
    assert plots.main([str(run_folder), "-o", str(tmp_path / "big.png"), "--window", str(10**20)]) == 0
    assert (tmp_path / "big.png").exists()  # a window past the run's episodes: all of them

    def full_disk(self, path, **kwargs):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError(28, "No space left on device", path)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", full_disk)
    capsys.readouterr()
    assert plots.main([str(run_folder), "-o", str(tmp_path / "full.png")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("plots.py: [Errno 28] No space left on device") and err.count("\n") == 1
    assert sorted(os.listdir(tmp_path)) == ["big.png", "binary", "home"]  # no partial figure


@pytest.mark.parametrize("broken", ["rng", "counters"])
def test_a_resume_from_a_checkpoint_without_its_rng_or_counters_is_one_line(run_folder, broken):
    # Its CRCs fine, an rng that is not JSON (or no counters) was a JSONDecodeError (KeyError) traceback.
    def edited(arrays):
        return {**arrays, "rng": np.array("{")} if broken == "rng" else {k: arrays[k] for k in arrays if k != broken}

    resume_refused_with_an_edited_checkpoint(run_folder, edited, "has no readable RNG state and step counters")


def test_of_two_runs_racing_for_one_checkpoint_one_sees_the_other(tmp_path, monkeypatch):
    # G (--save F/model.npz) checked F's LOCK before it took the checkpoint's lock: a run into F between the two
    # passed its checks too, and G wrote over F's checkpoint.
    (tmp_path / "f").mkdir()
    into_f, g = claim_config(tmp_path, "f"), claim_config(tmp_path, "g", str(tmp_path / "f" / "model.npz"))
    real, started = lock.check_save_owner, []

    def check_save_owner(config, outside):
        if config.logdir == g.logdir:  # G between taking its locks and checking F's: the run into F starts now
            with pytest.raises(a2cer.InputError, match=f"--save {g.save} is in use by process {os.getpid()}"):
                with lock.claim(into_f):
                    pass
            started.append(into_f.logdir)
        return real(config, outside)

    monkeypatch.setattr(lock, "check_save_owner", check_save_owner)
    with lock.claim(g):
        pass
    assert started == [into_f.logdir]


def test_a_file_where_a_checkpoints_lock_goes_is_kept_and_a_save_named_like_a_lock_refused(tmp_path):
    # Any plain file X.lock beside an outside --save X was truncated, given a pid and removed, the run refused or not.
    (tmp_path / "shared").mkdir()
    notes = tmp_path / "shared" / "new.npz.lock"
    notes.write_text("notes\n")
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "z"), "--save", str(tmp_path / "shared" / "new.npz"))
    assert_one_line_error(out, f"{notes} is not a run's lock")
    assert notes.read_text() == "notes\n" and not (tmp_path / "z").exists()
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "z"), "--save", str(notes) + "2.lock")
    assert_one_line_error(out, "is one of the run's own files or a lock's: name another")


@pytest.mark.parametrize("flags", [[], ["--overwrite"]])
def test_a_folder_of_other_files_with_a_runs_file_names_is_not_taken_for_a_run(tmp_path, flags):
    # A project folder with its own config.json and progress.csv: not "already holds a run" (whose --overwrite
    # deleted both), but refused before anything is written or removed. A run's config.json is kept as such.
    folder = tmp_path / "proj"
    folder.mkdir()
    (folder / "config.json").write_text('{"lr": 0.1}\n')
    (folder / "progress.csv").write_text("epoch,loss\n1,0.5\n")
    before = files_of(folder)
    out = cli("--total-steps", "400", "--logdir", str(folder), "--quiet", *flags)
    assert_one_line_error(out, "holds files of the names a run writes (config.json, progress.csv) but no run's")
    assert files_of(folder) == before
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "run"), "--quiet")
    assert out.returncode == 0, out.stderr
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "run"), "--quiet", *flags)
    assert out.returncode == (0 if flags else 2) and ("already holds a run" in out.stderr) != bool(flags)


def test_a_run_made_where_anothers_checkpoint_lies_leaves_that_run_resumable(tmp_path):
    # Run a saves outside its folder, in shared/; then a run is made in shared/. a goes on (its checkpoint is its
    # own), writing only that checkpoint there; a new run's --save into shared/ is still refused.
    (tmp_path / "shared").mkdir()
    ckpt = tmp_path / "shared" / "ck.npz"
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "a"), "--save", str(ckpt), "--quiet")
    assert out.returncode == 0, out.stderr
    out = cli("--total-steps", "400", "--seed", "2", "--logdir", str(tmp_path / "shared"), "--quiet")
    assert out.returncode == 0, out.stderr
    before = {k: v for k, v in files_of(tmp_path / "shared").items() if k != "ck.npz"}
    out = cli("--resume", str(tmp_path / "a"), "--total-steps", "800", "--quiet")
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["steps"] == 800
    assert {k: v for k, v in files_of(tmp_path / "shared").items() if k != "ck.npz"} == before
    out = cli("--total-steps", "400", "--logdir", str(tmp_path / "c"), "--save", str(tmp_path / "shared" / "c.npz"))
    assert_one_line_error(out, "is in the folder of another run")
    shutil.move(tmp_path / "a", tmp_path / "moved")  # the folder moved: its run still goes on
    out = cli("--resume", str(tmp_path / "moved"), "--total-steps", "1200", "--quiet")
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "moved" / "summary.json").read_text())["steps"] == 1200


def test_a_run_stopped_before_its_first_checkpoint_is_not_sent_to_resume(run_folder):
    # A kill -9 before the first checkpoint: the same command said "pass --resume", which said "it has no checkpoint"
    # and nothing more. Both now name --overwrite; a run with its checkpoint is still sent to --resume.
    out = cli("--total-steps", "400", "--logdir", str(run_folder), "--save", str(run_folder / "other.npz"))
    assert_one_line_error(out, "already holds a run: pass --resume")  # its own checkpoint is there
    (run_folder / "model.npz").unlink()
    before = files_of(run_folder)
    out = cli("--total-steps", "400", "--logdir", str(run_folder))
    assert_one_line_error(out, "holds a run without its checkpoint")
    assert "put it back to --resume, --overwrite starts afresh" in out.stderr
    out = cli("--resume", str(run_folder))
    assert_one_line_error(out, "(moved away, or the run stopped before its first): put it back, or its command with")
    assert files_of(run_folder) == before


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"config": None}, "no readable config.json (AttributeError"),
        (
            {"config": {}},
            "its config.json has no env, seed, nenvs, nsteps (edited by hand?)",
        ),  # "model.npz is another run's"
        ({"nenvs": "x"}, "the stored nenvs is 'x', not of type int"),  # TypeError tracebacks, in the checks
        ({"lr": "0.1"}, "the stored lr is '0.1', not of type float"),
        ({"seed": None}, "the stored seed is None"),
        ({"hidden": 64}, "the stored hidden is 64"),
        ({"env": 5}, "the stored env is 5, not of type str"),
        ({"prioritized": 1}, "the stored prioritized is 1, not of type bool"),
    ],
)
def test_a_resume_of_a_config_json_edited_by_hand_is_one_line_and_writes_nothing(run_folder, edit, message):
    path = run_folder / "config.json"
    doc = json.loads(path.read_text())
    doc = {**doc, **edit} if "config" in edit else {**doc, "config": {**doc["config"], **edit}}
    path.write_text(json.dumps(doc))
    before = files_of(run_folder)
    out = cli("--resume", str(run_folder), "--total-steps", "800")
    assert_one_line_error(out, message)
    assert files_of(run_folder) == before


def test_a_full_disk_at_the_summary_names_it_and_the_checkpoint_to_resume_from(tmp_path, monkeypatch):
    # It said only "[Errno 28] No space left on device": no file, no way on.
    logdir = tmp_path / "run"
    config = a2cer.preset_config("CartPole-v1", total_steps=800, quiet=True, logdir=str(logdir))
    real_write = full_disk_at(monkeypatch, "summary.json")
    summary = rf"cannot write {logdir / 'summary.json'} \(No space left on device\); the last good checkpoint is"
    with pytest.raises(OSError, match=summary + r" .* at step 800: --resume goes on from it"):
        a2cer.train(config)
    monkeypatch.setattr(runs, "write_atomic", real_write)  # space freed
    resumed = a2cer.train(a2cer.cli.config_from_dict(a2cer.Config, runs.stored_settings(str(logdir), {}), resume=True))
    assert resumed["steps"] == 800 and json.loads((logdir / "summary.json").read_text())["steps"] == 800


def test_bench_with_too_many_steps_for_the_memory_is_one_line():
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "bench.py"), "--env", "CartPole-v1", "--nsteps", str(10**9)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr  # a MemoryError traceback
    assert out.stderr.startswith("bench.py: Unable to allocate") and out.stderr.count("\n") == 1


def test_a_full_disk_as_a_sweep_stores_its_summary_is_one_line_and_the_runs_kept(tmp_path, monkeypatch, capsys):
    import sweep

    full_disk_at(monkeypatch, "summary.md")
    out = str(tmp_path / "s")
    args = ["--out", out, "--env", "CartPole-v1", "--setting=--buffer=0", "--seeds", "1", "--total-steps", "400"]
    assert sweep.main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"sweep.py: cannot write {out}/summary.md (No space left on device)") and err.count("\n") == 1
    assert json.loads((tmp_path / "s" / "CartPole-v1" / "buffer_0__seed1" / "summary.json").read_text())["steps"] == 400


def test_a_resume_from_a_checkpoint_whose_replay_position_was_edited_is_one_line(tmp_path):
    # replay/pos_size [99, 99] in a buffer of 2 was an IndexError traceback once training had started.
    run = tmp_path / "run"
    out = cli("--total-steps", "400", "--buffer", "2", "--sample", "1", "--logdir", str(run), "--quiet")
    assert out.returncode == 0, out.stderr
    message = "the checkpoint's replay position 99 and size 99 do not fit a buffer of 2"
    resume_refused_with_an_edited_checkpoint(
        run, lambda arrays: {**arrays, "replay/pos_size": np.array([99, 99])}, message
    )


def test_a_run_made_with_a_whole_float_for_an_int_setting_resumes(tmp_path):
    # The API takes total_steps=4e2; the stored 400.0 is not "edited by hand" (2.5 threads would be).
    logdir = tmp_path / "run"
    a2cer.train(a2cer.preset_config("CartPole-v1", total_steps=400.0, quiet=True, logdir=str(logdir)))
    out = cli("--resume", str(logdir), "--total-steps", "800", "--quiet")
    assert out.returncode == 0, out.stderr
    doc = json.loads((logdir / "config.json").read_text())
    (logdir / "config.json").write_text(json.dumps({**doc, "config": {**doc["config"], "nenvs": 2.5}}))
    assert_one_line_error(
        cli("--resume", str(logdir), "--total-steps", "1200"), "the stored nenvs is 2.5, not of type int"
    )


@pytest.mark.parametrize("where", ["CartPole-v1", "summary.md"])
def test_a_sweep_refuses_a_file_where_it_makes_a_folder_and_a_folder_where_it_writes_its_summary(tmp_path, where):
    # They were OSErrors said as a full disk, exit 1; summary.md's once every run had trained.
    out = tmp_path / "s"
    out.mkdir()
    (out / where).touch() if where == "CartPole-v1" else (out / where).mkdir()
    args = ["--out", str(out), "--env", "CartPole-v1", "--setting=--buffer=0", "--seeds", "1", "--total-steps", "400"]
    done = subprocess.run([sys.executable, os.path.join(ROOT, "sweep.py"), *args], capture_output=True, text=True)
    message = "is a file where the sweep makes a folder" if where == "CartPole-v1" else "where the sweep writes its"
    assert done.returncode == 2 and message in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert os.listdir(out) == [where] and "runs to do" not in done.stdout


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"obs_rms/count": np.array([1.0, 2.0])}, "the checkpoint's obs_rms (mean, var, count) has shapes"),
        ({"obs_rms/var": np.ones(3)}, "has shapes [(4,), (3,), ()], not (4,) twice and a number"),
        ({"seconds": np.array("x")}, "holds wall seconds that are not a number"),  # a ValueError at float()
    ],
)
def test_a_resume_from_a_checkpoint_whose_statistics_or_seconds_were_edited_is_one_line(tmp_path, edit, message):
    run = tmp_path / "run"
    out = cli("--total-steps", "400", "--norm-obs", "--logdir", str(run), "--quiet")
    assert out.returncode == 0, out.stderr
    resume_refused_with_an_edited_checkpoint(run, lambda arrays: {**arrays, **edit}, message)
