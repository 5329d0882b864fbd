"""envs.py: observation normalisation and return-based reward scaling, against formulas written out."""

import gc
import os
import signal
import subprocess
import sys
import types
import weakref

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import Envs


def scaled_by_hand(rewards, dones, gamma, live, eps=1e-4):
    """The discounted return of each step (restarting after every episode end), the variance of all the
    live ones so far (with RunningMeanStd's prior: mean 0, var 1, weight eps), and each reward scaled by it."""
    g = np.zeros(rewards.shape[1])
    seen, out = [], []
    for r, d, alive in zip(rewards, dones, live, strict=True):
        g = g * gamma + r
        seen.append(g[alive])
        x = np.concatenate(seen)
        var = (eps + ((x - x.mean()) ** 2).sum() + x.mean() ** 2 * eps * len(x) / (len(x) + eps)) / (len(x) + eps)
        out.append(np.clip(r / np.sqrt(var + 1e-8), -Envs.REWARD_CLIP, Envs.REWARD_CLIP))
        g = np.where(d, 0.0, g)
    return np.array(out)


def test_reward_scaling_restarts_the_return_at_episode_ends_and_clips():
    envs = Envs("CartPole-v1", 3, seed=0, norm_reward=True, gamma=0.9)
    rng = np.random.default_rng(1)
    rewards = rng.normal(0.0, 5.0, (200, 3))
    dones = rng.random((200, 3)) < 0.2
    dones[-2] = False  # so that the last step is live
    live = ~np.vstack([np.zeros((1, 3), bool), dones[:-1]])  # the step after an episode end is a reset step
    rewards[~live] = 0.0  # as Gymnasium gives them
    rewards[-1] = [1000.0, -1000.0, 0.0]  # after ~480 ordinary returns, 1000 / std is above 10: clipped
    scaled = np.array([envs.scale_reward(r, d, a) for r, d, a in zip(rewards, dones, live, strict=True)])
    np.testing.assert_allclose(scaled, scaled_by_hand(rewards, dones, 0.9, live), rtol=1e-9, atol=1e-12)
    assert scaled[-1, 0] == Envs.REWARD_CLIP and scaled[-1, 1] == -Envs.REWARD_CLIP
    envs.close()


def test_reward_scaling_is_frozen_at_evaluation():
    envs = Envs("CartPole-v1", 2, seed=0, norm_reward=True)
    for r in np.random.default_rng(2).normal(size=(20, 2)):
        envs.scale_reward(r, np.array([False, False]), np.array([True, True]))
    var = envs.ret_rms.var
    envs.training = False
    out = envs.scale_reward(np.array([3.0, -1.0]), np.array([True, False]), np.array([True, True]))
    assert envs.ret_rms.var == var  # statistics frozen
    np.testing.assert_allclose(out, np.array([3.0, -1.0]) / np.sqrt(var + 1e-8))
    envs.close()


def test_normalize_obs_is_the_clipped_z_score_of_the_running_statistics():
    envs = Envs("CartPole-v1", 2, seed=0, norm_obs=True)
    data = np.random.default_rng(3).normal([1.0, -2.0, 0.5, 4.0], [1.0, 3.0, 0.1, 2.0], (500, 4))
    envs.update_obs_stats(data)
    spread = data.mean(0) + np.array([[-3.0], [-1.0], [0.5], [2.5]]) * data.std(0)  # inside the clip, off the mean
    obs = np.vstack([spread, [[100.0, 0.0, -100.0, 4.0]]])
    z = (obs - data.mean(0)) / data.std(0)  # the running statistics' prior (count 1e-4) moves them by up to 2e-5
    np.testing.assert_allclose(envs.normalize_obs(obs), np.clip(z, -10, 10), rtol=1e-4, atol=1e-6)
    assert envs.normalize_obs(obs)[4, 0] == 10.0 and envs.normalize_obs(obs)[4, 2] == -10.0
    assert Envs("CartPole-v1", 1, seed=0).normalize_obs(obs) is obs  # without --norm-obs: unchanged
    envs.close()


def test_a_vector_env_that_does_not_autoreset_next_step_is_refused_and_closed(monkeypatch):
    # The trainer reads the step after an episode end as its reset row (never trained on); in SAME_STEP mode
    # that row would be a real step, and the final observation would be lost: refuse such an env up front.
    made = []

    def same_step(env_id, num_envs, workers=False, fire_reset=False):
        mode = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync", vector_kwargs=mode)
        made.append(env)
        return env

    monkeypatch.setattr(envs, "make_vector_env", same_step)
    with pytest.raises(envs.InputError, match="the trainer needs NEXT_STEP"):
        Envs("CartPole-v1", 2, seed=0)
    assert made and made[0].closed


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER_ENVS = "import numpy as np; from envs import Envs; e = Envs('CartPole-v1', 2, seed=0, workers=True); e.reset()"
CUT_SHORT = "; e.env.step_async(np.zeros(2, dtype=np.int64)); e.env.parent_pipes[0].recv()"  # one result taken


@pytest.mark.parametrize("cut_short", [False, True])
def test_a_process_whose_worker_envs_were_never_closed_still_ends(cut_short):
    """The workers ignore SIGTERM (the trainer checkpoints, then closes them): an Envs left open by an error or a
    Ctrl-C (bench.py has no stop handler) made multiprocessing wait for them at exit forever; and a step cut short
    (its results partly taken) made Gymnasium's own close wait for the rest forever. envs.kill_workers ends them."""
    code = WORKER_ENVS + (CUT_SHORT if cut_short else "")  # as when a Ctrl-C lands in step_wait
    out = subprocess.run([sys.executable, "-c", code + "; raise SystemExit(3)"], cwd=ROOT, capture_output=True,
                         text=True, timeout=20)  # fmt: skip
    assert out.returncode == 3, out.stderr


def test_a_closed_envs_leaves_nothing_for_the_exit():
    two = Envs("CartPole-v1", 2, seed=0, workers=True)
    two.close()
    alive = weakref.ref(two.env)
    del two
    gc.collect()
    assert alive() is None  # the exit hook (which held the vector env) is gone with the close


def test_an_envs_dropped_unclosed_ends_its_workers_at_once():
    """An Envs with workers that is never closed (a notebook's reassigned variable): its workers were left until the
    exit, 16 processes per Envs. Now they end once it is garbage-collected; a closed one's vector env is left as is."""
    dropped, closed = Envs("CartPole-v1", 2, seed=0, workers=True), Envs("CartPole-v1", 2, seed=0, workers=True)
    processes, vector_env = dropped.env.processes, dropped.env
    closed.close()
    del dropped
    gc.collect()
    assert not any(process.is_alive() for process in processes) and vector_env.closed
    plain = Envs("CartPole-v1", 2, seed=0)  # no workers: its vector env closes itself when collected, as before
    vector_env = plain.env
    plain.end_workers()
    assert not vector_env.closed
    plain.close()


def test_kill_workers_kills_every_worker_before_it_waits_for_one():
    """A second Ctrl-C in the wait for one worker left the rest running (they ignore SIGTERM): the exit then hung."""

    class Worker:
        killed = False

        def kill(self):
            self.killed = True

        def join(self):
            assert all(worker.killed for worker in workers), "waited for a worker before the others were killed"

    workers = [Worker() for _ in range(3)]
    vector_env = types.SimpleNamespace(processes=workers, closed=False)
    envs.kill_workers(vector_env, os.getpid())
    assert vector_env.closed


def test_closing_an_envs_whose_step_was_cut_short_ends_its_workers():
    """A Ctrl-C or a kill inside a step (some results taken) then close(): Gymnasium's close waited forever for
    the results already taken."""
    code = WORKER_ENVS + CUT_SHORT + "; e.close(); print(all(not p.is_alive() for p in e.env.processes))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "True", out.stderr


def test_a_ctrl_c_while_the_workers_are_forked_is_raised_once_they_are(monkeypatch):
    """The workers are forked with SIGINT and SIGTERM held (they ignore both for good); a Ctrl-C in that second was
    dropped (the parent ignored it too), and a run went on to its end. Now it is raised once the exit hook is set."""
    made, make_vec = [], gym.make_vec

    def make_then_ctrl_c(*args, **kwargs):
        made.append(make_vec(*args, **kwargs))
        for pid in (os.getpid(), *(process.pid for process in made[-1].processes)):  # a Ctrl-C to the process group
            os.kill(pid, signal.SIGINT)
        return made[-1]

    monkeypatch.setattr(envs.gym, "make_vec", make_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt) as caught:  # its traceback keeps the half-made Envs
        Envs("CartPole-v1", 2, seed=0, workers=True)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler as it was
    made[0].reset(seed=0), made[0].step(np.zeros(2, dtype=np.int64))  # the workers took the Ctrl-C and go on
    del caught
    gc.collect()
    assert not any(process.is_alive() for process in made[0].processes)  # and end with the Envs nobody can close


def test_an_env_the_trainer_cannot_use_is_refused_with_its_workers_ended(monkeypatch):
    made, make = [], envs.make_vector_env
    monkeypatch.setattr(envs, "make_vector_env", lambda *args: made.append(make(*args)) or made[-1])
    with pytest.raises(envs.InputError, match="observation space"):
        Envs("Blackjack-v1", 2, seed=0, workers=True)  # a Tuple of Discrete observations
    assert made[0].closed and not any(process.is_alive() for process in made[0].processes)
