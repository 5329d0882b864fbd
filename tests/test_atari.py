"""Atari: the DeepMind preprocessing on a real ALE game, episodic life, reward clipping, image replay."""

import importlib.util
import json
import os
import subprocess
import sys
import time

import numpy as np
import procs
import pytest

import a2cer
import cli
import envs as envs_module
import nets
import runs
from envs import Envs, InputError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
needs_ale = pytest.mark.skipif(
    importlib.util.find_spec("ale_py") is None or importlib.util.find_spec("cv2") is None,
    reason="ale-py or opencv is not installed (pip install -r requirements-atari.txt)",
)


@pytest.mark.parametrize("env_id", ["SpaceFooNoFrameskip-v4", "Breakout-v4", "ALE/Pong-v5", "BeamRiderNoFrameskip-v4"])
def test_an_atari_id_without_ale_says_what_to_install(monkeypatch, env_id):
    # what this machine would see without ale-py: no ALE ids in the registry
    without_ale = [
        i for i in envs_module.makeable_ids() if not str(envs_module.gym.spec(i).entry_point).startswith("ale")
    ]
    monkeypatch.setattr(envs_module, "ale_py", None)
    monkeypatch.setattr(envs_module, "makeable_ids", lambda: without_ale)
    monkeypatch.setattr(envs_module.gym, "spec", lambda i: (_ for _ in ()).throw(envs_module.gym.error.Error(i)))
    with pytest.raises(InputError, match=r"looks like an Atari game: pip install -r requirements-atari.txt$"):
        envs_module.check_env_id(env_id)


@needs_ale
@pytest.mark.parametrize("typed", ["Pong-v5", "PongNoFrameskip-v5", "ALE/PongNoFrameskip-v4"])
def test_a_mistyped_atari_id_suggests_the_noframeskip_v4_id_first(typed):
    # Pong-v5 suggested Pong-v4, Pong-v0, ALE/Pong-v5: ids without a preset (and, for v5, with sticky actions).
    with pytest.raises(InputError, match=r"did you mean PongNoFrameskip-v4[,?]"):
        envs_module.check_env_id(typed)


def test_env_suggestions_are_ids_this_installation_can_make():
    with pytest.raises(InputError) as error:
        envs_module.check_env_id("CartPol-v1")
    assert "CartPole-v1" in str(error.value) and "phys2d" not in str(error.value)  # phys2d/ needs JAX
    with pytest.raises(InputError) as error:
        envs_module.check_env_id("Hoper-v5")
    assert "Hopper-v5" in str(error.value) and "Hopper-v3" not in str(error.value)  # v3 needs mujoco-py


@needs_ale
def test_preprocessing_gives_stacks_of_four_84x84_grayscale_frames():
    env = Envs("PongNoFrameskip-v4", 2, seed=0)
    obs = env.reset()
    assert obs.shape == (2, 84, 84, 4) and obs.dtype == np.uint8  # channels last
    prev = env.step(np.zeros(2, dtype=np.int64)).obs
    nxt = env.step(np.zeros(2, dtype=np.int64)).obs
    np.testing.assert_array_equal(nxt[..., :3], prev[..., 1:])  # the stack moves on by one frame
    env.close()


@needs_ale
@pytest.mark.parametrize("training", [True, False])
def test_a_lost_life_is_terminal_only_for_training_and_the_game_goes_on(training):
    env = Envs("BreakoutNoFrameskip-v4", 1, seed=0)
    env.training = training
    env.reset()
    start_lives = int(env.lives[0])
    rng = np.random.default_rng(0)
    lost = False
    for _ in range(2000):
        step = env.step(rng.integers(0, 4, 1))
        if lost := (training and step.terminated[0]) or env.env.envs[0].unwrapped.ale.lives() < start_lives:
            break
    assert lost  # a life was lost within the 2000 steps (else the checks below would hold trivially)
    assert start_lives == 5 and not step.truncated[0] and step.episodes == []  # the game is not over
    assert step.terminated[0] == training  # terminal for the returns while training, not at evaluation
    after = env.step(np.array([1]))
    assert not after.reset_step[0]  # no autoreset: the same game continues
    env.close()


@needs_ale
def test_training_rewards_are_clipped_but_the_monitor_keeps_the_score():
    env = Envs("BreakoutNoFrameskip-v4", 2, seed=0)
    env.reset()
    real_step = env.env.step

    def step_with_big_rewards(actions):
        obs, reward, terminated, truncated, info = real_step(actions)
        return obs, np.array([7.0, -3.0]), np.array([True, False]), truncated, info

    env.env.step = step_with_big_rewards
    step = env.step(np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(step.reward, [1.0, -1.0])
    assert step.episodes == [(7.0, 1, 0)]
    env.close()


@needs_ale
def test_atari_trains_with_image_replay(tmp_path, capsys):
    config = a2cer.preset_config(
        "PongNoFrameskip-v4", nenvs=2, nsteps=3, buffer=2, sample=1, total_steps=24, logdir=str(tmp_path / "r")
    )
    summary = a2cer.train(config)
    assert summary["steps"] == 24
    frames_kib = 2 * 2 * (3 + 1) * 4 * 84 * 84 / 1024  # threads x buffer x (t_max + 1) x stack x 84 x 84 bytes
    printed = float(capsys.readouterr().out.split("replay storage: ")[1].split(" KiB")[0].replace(",", ""))
    assert frames_kib <= printed < frames_kib + 1  # uint8 frames are nearly all of it
    with np.load(summary["model"]) as data:
        assert data["replay/obs"].dtype == np.uint8 and data["replay/obs"].shape == (2, 2, 4, 84, 84, 4)
        assert data["param/trunk.0.W"].shape == (8, 8, 4, 32)


def train_small(env_id: str, logdir, given: str | None, monkeypatch, **overrides) -> int:
    """A few steps of ``env_id`` in ``logdir`` with OPENBLAS_NUM_THREADS ``given`` as a2cer loaded (None: unset).
    -> the BLAS threads in use after it, which config.json must record."""
    monkeypatch.setattr(a2cer, "BLAS_THREADS", given)
    small = dict(nenvs=2, nsteps=2, total_steps=4, workers=False, quiet=True)
    a2cer.train(a2cer.preset_config(env_id, logdir=str(logdir), **{**small, **overrides}))
    threads = runs.blas_function("openblas_get_num_threads")()
    assert nets.COPY_THREADS == threads  # the CNN's im2col and col2im copies run in as many threads
    assert json.loads((logdir / "config.json").read_text())["blas_threads"]["OPENBLAS_NUM_THREADS"] == str(threads)
    return threads


needs_openblas = pytest.mark.skipif(runs.blas_function("openblas_get_num_threads") is None, reason="not OpenBLAS")


@needs_ale
@needs_openblas
def test_atari_trains_with_two_blas_threads_and_an_mlp_with_one_unless_a_count_is_given(tmp_path, monkeypatch):
    # The CNN's products take the core the emulator workers leave idle (bench.py: Pong A2C 1.2x, replay 1.4x); an
    # MLP's small ones are faster on one. config.json records the count in use, which a resume must repeat.
    pong, cartpole = "PongNoFrameskip-v4", "CartPole-v1"
    for given, env_id, expected in ((None, pong, 2), (None, cartpole, 1), ("abc", pong, 2), ("1", pong, 1),
                                    (" 3", cartpole, 3), ("0", cartpole, 1)):  # fmt: skip
        assert train_small(env_id, tmp_path / f"{env_id}-{given}", given, monkeypatch) == expected, (given, env_id)


@needs_ale
@needs_openblas
@pytest.mark.parametrize("env_id, first", [("PongNoFrameskip-v4", "1"), ("CartPole-v1", "2")])
def test_a_resume_keeps_the_blas_threads_its_run_had_unless_a_count_is_given(tmp_path, monkeypatch, env_id, first):
    # A Pong run of one thread (sweep.py's, or an older one) resumed without a count took two, which round otherwise.
    logdir = tmp_path / "run"
    train_small(env_id, logdir, first, monkeypatch)
    assert train_small(env_id, logdir, None, monkeypatch, total_steps=8, resume=True) == int(first)
    assert train_small(env_id, logdir, "3", monkeypatch, total_steps=12, resume=True) == 3


@needs_ale
def test_the_command_line_trains_atari_with_two_blas_threads_when_none_are_given(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}  # a2cer.py sees no count
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), "--env", "PongNoFrameskip-v4", "--nenvs", "2"]
    cmd += ["--nsteps", "2", "--total-steps", "4", "--quiet", "--logdir", str(tmp_path / "run")]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "run" / "config.json").read_text())["blas_threads"]["OPENBLAS_NUM_THREADS"] == "2"


def noop_game(fire_reset: bool, steps: int) -> tuple[int, list]:
    """Breakout played with NOOP only for ``steps`` agent steps. -> (lives left, finished episodes)."""
    env = Envs("BreakoutNoFrameskip-v4", 1, seed=0, fire_reset=fire_reset)
    env.reset()
    episodes = []
    for _ in range(steps):
        episodes += env.step(np.zeros(1, dtype=np.int64)).episodes
    lives = env.env.envs[0].unwrapped.ale.lives()
    env.close()
    return lives, episodes


@needs_ale
def test_fire_reset_serves_breakouts_ball_after_the_reset_and_every_lost_life():
    lives, episodes = noop_game(fire_reset=False, steps=1500)
    assert lives == 5 and episodes == []  # without FIRE the ball never comes: the game stands still
    lives, episodes = noop_game(fire_reset=True, steps=1500)
    assert len(episodes) >= 1  # all five balls were served and missed: the game ended


@needs_ale
def test_fire_reset_needs_an_atari_game_with_a_fire_action():
    with pytest.raises(InputError, match="no FIRE action"):
        envs_module.atari_wrappers("FreewayNoFrameskip-v4", fire_reset=True)
    with pytest.raises(InputError, match="for Atari games"):
        envs_module.atari_wrappers("CartPole-v1", fire_reset=True)
    assert a2cer.preset_config("BreakoutNoFrameskip-v4").fire_reset
    assert a2cer.preset_config("BeamRiderNoFrameskip-v4").fire_reset
    assert not a2cer.preset_config("PongNoFrameskip-v4").fire_reset
    assert not cli.config_from_dict(a2cer.Config, {"env": "PongNoFrameskip-v4"}).fire_reset  # runs made before the flag


@needs_ale
@pytest.mark.parametrize("kill", [False, True])
def test_a_ctrl_c_or_a_kill_ends_bench_py_and_its_emulator_workers(tmp_path, kill):
    """A Ctrl-C (SIGINT to the process group) during bench.py's Pong runs: one line and exit 130. bench.py has no
    stop handler, so its vector envs are never closed: the workers, which ignore SIGINT and SIGTERM, kept the process
    from ending (envs.kill_workers). A kill (SIGTERM to bench.py alone): one line and exit 143; the workers, left at
    the default action, each printed a BrokenPipeError traceback."""
    cmd = [sys.executable, os.path.join(ROOT, "bench.py"), "--env", "PongNoFrameskip-v4", "--nenvs", "2"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stderr=subprocess.PIPE, text=True, process_group=0)
    children = f"/proc/{proc.pid}/task/{proc.pid}/children"
    deadline = time.monotonic() + 60
    while len(open(children).read().split()) < 6 and time.monotonic() < deadline:  # 3 vector envs x 2 workers
        time.sleep(0.1)
    time.sleep(1.0)  # the warm-up
    _, err = procs.kill(proc, timeout=30, times=2) if kill else procs.ctrl_c(proc, timeout=30)  # a worker left running
    line = "bench.py: stopped by SIGTERM" if kill else "bench.py: interrupted"  # would hold stderr open: a timeout
    assert (proc.returncode, err.strip().splitlines()[-1]) == (143 if kill else 130, line) and "Error" not in err, err
