"""a2cer.py: returns, V-trace, the replay buffer, the minibatch rule, the run outputs and learning."""

import collections
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np
import pytest
from test_atari import needs_ale
from test_reliability import cli as run_cli  # running a2cer.py as a user does

import a2cer
import cli
import nets
import runs
from a2cer import Config, nstep_returns, vtrace
from envs import Envs
from replay import ReplayBuffer, Trajectories

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
F, T = False, True


def returns_of(rewards, values, terminated, truncated, gamma):
    return nstep_returns(
        np.array(rewards, float), np.array(values, float), np.array(terminated), np.array(truncated), gamma
    )


# --- Algorithm 1's returns against hand-worked examples --------------------------------------


def test_returns_bootstrap_at_the_segment_end():
    # R <- V(s_3) = 10; R2 = 1 + .5 * 10 = 6; R1 = 1 + .5 * 6 = 4; R0 = 1 + .5 * 4 = 3
    r = returns_of([1, 1, 1], [0, 0, 0, 10], [F, F, F], [F, F, F], 0.5)
    np.testing.assert_allclose(r, [3, 4, 6])


def test_returns_terminal_inside_the_segment():
    # step 1 is terminal: R1 = r1 = 2 (no bootstrap); step 2 is the NEXT_STEP reset: R2 = 0 + .5 * V(s_3) = 4
    r = returns_of([1, 2, 0], [5, 5, 5, 8], [F, T, F], [F, F, F], 0.5)
    np.testing.assert_allclose(r, [1 + 0.5 * 2, 2, 4])


def test_returns_truncation_inside_the_segment_bootstraps_from_the_final_observation():
    # step 1 hits the time limit: R1 = r1 + .5 * V(final obs) = 2 + .5 * 6 (values[2] is the final obs)
    r = returns_of([1, 2, 0], [5, 5, 6, 8], [F, F, F], [F, T, F], 0.5)
    np.testing.assert_allclose(r, [1 + 0.5 * 5, 5, 4])


def test_returns_terminal_wins_over_truncation():
    r = returns_of([1, 2], [5, 5, 6], [F, T], [F, T], 0.5)
    np.testing.assert_allclose(r, [2, 2])


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.95])
def test_lambda_returns_are_gae_plus_values(lam):
    rewards, values, terminated, truncated = random_segments(np.random.default_rng(4))
    gamma = 0.9
    # GAE (Schulman et al. 2016) written out: delta_t = r_t + gamma V_{t+1} - V_t, A_t = delta_t + gamma lam A_{t+1}
    next_values = np.where(terminated, 0.0, values[..., 1:])
    delta = rewards + gamma * next_values - values[..., :-1]
    adv = np.zeros_like(rewards)
    acc = np.zeros(rewards.shape[:-1])
    for t in reversed(range(rewards.shape[-1])):
        acc = delta[..., t] + gamma * lam * np.where(terminated[..., t] | truncated[..., t], 0.0, acc)
        adv[..., t] = acc
    got = nstep_returns(rewards, values, terminated, truncated, gamma, lam)
    np.testing.assert_allclose(got, adv + values[..., :-1], rtol=1e-12, atol=1e-12)


def test_lambda_one_is_the_discounted_sum_to_each_episode_end():
    # Closed form, not the recursion: R_i = sum_j gamma^(j-i) r_j up to the segment's or the episode's
    # end e, plus gamma^(e-i+1) V(s_{e+1}) unless e is terminal (V(final obs) after a time limit).
    rewards, values, terminated, truncated = random_segments(np.random.default_rng(5))
    expected = np.empty_like(rewards)
    T = rewards.shape[-1]
    for idx in np.ndindex(rewards.shape[:-1]):
        for i in range(T):
            e = next((j for j in range(i, T) if terminated[idx][j] or truncated[idx][j]), T - 1)
            total = sum(0.9 ** (j - i) * rewards[idx][j] for j in range(i, e + 1))
            if not terminated[idx][e]:
                total += 0.9 ** (e - i + 1) * values[idx][e + 1]
            expected[idx][i] = total
    np.testing.assert_allclose(nstep_returns(rewards, values, terminated, truncated, 0.9, 1.0), expected, atol=1e-12)


# --- V-trace ---------------------------------------------------------------------------------


def random_segments(rng, shape=(3, 4, 6)):
    rewards = rng.standard_normal(shape)
    values = rng.standard_normal((*shape[:-1], shape[-1] + 1))
    terminated = rng.random(shape) < 0.15
    truncated = ~terminated & (rng.random(shape) < 0.15)
    return rewards, values, terminated, truncated


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vtrace_equals_nstep_returns_on_policy(seed):
    rewards, values, terminated, truncated = random_segments(np.random.default_rng(seed))
    vs, adv, rho = vtrace(rewards, values, terminated, truncated, np.zeros_like(rewards), 0.9)
    returns = nstep_returns(rewards, values, terminated, truncated, 0.9)
    np.testing.assert_allclose(vs, returns, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(adv, returns - values[..., :-1], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(rho, 1.0)


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.95])
def test_vtrace_with_lambda_equals_the_lambda_returns_on_policy(lam):
    rewards, values, terminated, truncated = random_segments(np.random.default_rng(7))
    assert terminated.any() and truncated.any()  # episode ends of both kinds inside the segments
    vs, _, _ = vtrace(rewards, values, terminated, truncated, np.zeros_like(rewards), 0.9, lam)
    np.testing.assert_allclose(vs, nstep_returns(rewards, values, terminated, truncated, 0.9, lam), rtol=0, atol=1e-12)


def test_vtrace_lambda_off_policy_by_hand_across_an_episode_end():
    # Three steps, gamma .5, lam .8; step 1 is terminal, so step 2 starts a new episode (bootstrap V(x_3)).
    rewards, values = np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 5.0, 4.0])
    ratio = np.array([0.5, 2.0, 0.25])  # rho = c/lam = 0.5, 1 (truncated), 0.25
    vs, adv, rho = vtrace(rewards, values, np.array([F, T, F]), np.array([F, F, F]), np.log(ratio), 0.5, 0.8)
    d0, d1, d2 = 0.5 * (1 + 0.5 * 2 - 1), 1.0 * (2 + 0 - 2), 0.25 * (3 + 0.5 * 4 - 5)  # no V(x_2) after the terminal
    v2 = 5 + d2
    v1 = 2 + d1  # the recursion stops at the terminal
    v0 = 1 + d0 + 0.5 * (0.8 * 0.5) * (v1 - 2)  # c_0 = lam min(1, rho_0) = 0.4
    np.testing.assert_allclose(vs, [v0, v1, v2])
    np.testing.assert_allclose(adv, [1 + 0.5 * v1 - 1, 2 - 2, 3 + 0.5 * 4 - 5])  # r + gamma v_{s+1} - V(x_s)
    np.testing.assert_allclose(rho, [0.5, 1.0, 0.25])


def test_vtrace_off_policy_by_hand():
    # Two steps, no episode end, gamma .5; pi/mu = 0.5 at step 0 and 2 (truncated to 1) at step 1.
    rewards, values = np.array([1.0, 2.0]), np.array([1.0, 2.0, 4.0])
    log_ratio = np.log([0.5, 2.0])
    vs, adv, rho = vtrace(rewards, values, np.array([F, F]), np.array([F, F]), log_ratio, 0.5)
    d0, d1 = 0.5 * (1 + 0.5 * 2 - 1), 1.0 * (2 + 0.5 * 4 - 2)  # rho_t (r_t + gamma V_{t+1} - V_t)
    v1 = 2 + d1
    v0 = 1 + d0 + 0.5 * 0.5 * (v1 - 2)  # Remark 1: c_0 = 0.5
    np.testing.assert_allclose(vs, [v0, v1])
    np.testing.assert_allclose(adv, [1 + 0.5 * v1 - 1, 2 + 0.5 * 4 - 2])
    np.testing.assert_allclose(rho, [0.5, 1.0])


def test_vtrace_clips_the_trace_coefficient_as_well_as_rho():
    # Three steps, no episode end, gamma .5: pi/mu = 2 at step 0 (rho_0 = c_0 = 1, not 2), 0.5 at step 1.
    rewards, values = np.array([1.0, 0.0, 2.0]), np.array([0.0, 1.0, 3.0, 2.0])
    vs, _, rho = vtrace(rewards, values, np.array([F, F, F]), np.array([F, F, F]), np.log([2.0, 0.5, 1.0]), 0.5)
    d0, d1, d2 = 1 + 0.5 * 1 - 0, 0.5 * (0 + 0.5 * 3 - 1), 2 + 0.5 * 2 - 3  # rho_t (r_t + gamma V_{t+1} - V_t)
    v2 = 3 + d2
    v1 = 1 + d1 + 0.5 * 0.5 * (v2 - 3)  # c_1 = 0.5
    v0 = 0 + d0 + 0.5 * 1.0 * (v1 - 1)  # c_0 = min(1, 2) = 1
    np.testing.assert_allclose(vs, [v0, v1, v2], rtol=1e-12)
    np.testing.assert_array_equal(rho, [1.0, 0.5, 1.0])


# --- The replay buffer (Sec. III-B) ------------------------------------------------------------


@pytest.fixture(scope="module")
def cartpole():
    envs = Envs("CartPole-v1", 3, seed=0)
    yield envs
    envs.close()


def tagged(envs, n, t, tag, first_return=None):
    """One trajectory per thread whose rewards are all ``tag * 100 + thread`` (to recognise it)."""
    traj = Trajectories.zeros(n, 1, t, envs)
    traj.rewards[:] = tag * 100 + np.arange(n)[:, None, None]
    if first_return is not None:
        traj.returns[:, 0, 0] = first_return
    return traj


def ids(traj):
    return traj.rewards[:, :, 0] // 100, traj.rewards[:, :, 0] % 100  # (N, M) tags, (N, M) threads


def test_replay_fifo_eviction(cartpole):
    buf = ReplayBuffer(4, 3, 2, cartpole)
    for tag in range(7):
        buf.add(tagged(cartpole, 3, 2, tag))
    assert buf.size == 4
    tags, _ = ids(buf.sample(4, np.random.default_rng(0), False, 1.0))
    assert all(sorted(row) == [3, 4, 5, 6] for row in tags.tolist())  # the oldest three were dropped


def test_replay_samples_without_replacement_from_the_own_thread(cartpole):
    buf = ReplayBuffer(8, 3, 2, cartpole)
    for tag in range(8):
        buf.add(tagged(cartpole, 3, 2, tag))
    rng = np.random.default_rng(1)
    seen = set()
    for _ in range(50):
        tags, threads = ids(buf.sample(5, rng, False, 1.0))
        assert tags.shape == (3, 5)
        np.testing.assert_array_equal(threads, np.arange(3)[:, None] * np.ones((1, 5)))  # thread separation
        assert all(len(set(row)) == 5 for row in tags.tolist())  # no trajectory twice
        seen.update(tags.ravel().tolist())
    assert seen == set(range(8))


@pytest.mark.parametrize("prioritized", [True, False])
def test_replay_gives_all_while_fewer_are_stored(cartpole, prioritized):
    buf = ReplayBuffer(10, 3, 2, cartpole)
    for tag in (1, 2, 3):  # tags from 1: an empty slot (all zeros) would read as tag 0, thread 0
        buf.add(tagged(cartpole, 3, 2, tag))
    for seed in range(5):
        tags, threads = ids(buf.sample(5, np.random.default_rng(seed), prioritized, 1.0))
        assert tags.shape == (3, 3) and all(sorted(row) == [1, 2, 3] for row in tags.tolist())
        assert (threads == np.arange(3)[:, None]).all()  # each thread samples its own row only


def test_replay_state_round_trips_and_refuses_another_shape(cartpole):
    buf = ReplayBuffer(4, 3, 2, cartpole)
    for tag in range(6):  # wrapped around: pos 2, size 4
        buf.add(tagged(cartpole, 3, 2, tag, first_return=float(tag)))
    restored = ReplayBuffer(4, 3, 2, cartpole)
    restored.load_state_dict(buf.state_dict())
    assert (restored.pos, restored.size) == (buf.pos, buf.size) == (2, 4)
    for k, v in buf.data.arrays().items():
        np.testing.assert_array_equal(getattr(restored.data, k), v, err_msg=k)
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    assert (ids(buf.sample(2, rng_a, True, 1.0))[0] == ids(restored.sample(2, rng_b, True, 1.0))[0]).all()
    with pytest.raises(a2cer.InputError, match="does not fit this run"):
        ReplayBuffer(5, 3, 2, cartpole).load_state_dict(buf.state_dict())


def sample_frequencies(buf, temperature, draws=20000):
    rng = np.random.default_rng(2)
    counts = np.zeros(buf.size)
    for _ in range(draws // 3):
        tags, _ = ids(buf.sample(1, rng, True, temperature))
        np.add.at(counts, tags.ravel().astype(int), 1)
    return counts / counts.sum()


def test_prioritized_probabilities_match_the_softmax(cartpole):
    g = np.array([1.0, 2.0, 0.0, -1.0, 2.5])
    buf = ReplayBuffer(5, 3, 2, cartpole)
    for tag, ret in enumerate(g):
        buf.add(tagged(cartpole, 3, 2, tag, first_return=ret))
    p = np.exp((g - g.max()) / 1.5)
    p /= p.sum()
    freq = sample_frequencies(buf, 1.5)
    # 19,998 draws: one standard error is at most sqrt(.25 / 19998) = .0035; allow 4 of them.
    np.testing.assert_allclose(freq, p, atol=0.014)
    np.testing.assert_allclose(sample_frequencies(buf, 1e6), np.full(5, 0.2), atol=0.014)  # huge T: uniform


def test_prioritized_sampling_of_two_without_replacement_matches_sequential_draws(cartpole):
    # k = 2 of 3: the Gumbel-top-k pair must be distributed as drawing one with p, then one of the rest
    # with p renormalised: P({i, j}) = p_i p_j / (1 - p_i) + p_j p_i / (1 - p_j).
    g = np.array([0.0, 1.0, 2.0])
    buf = ReplayBuffer(3, 3, 2, cartpole)
    for tag, ret in enumerate(g):
        buf.add(tagged(cartpole, 3, 2, tag, first_return=ret))
    p = np.exp(g - g.max()) / np.exp(g - g.max()).sum()
    rng, counts = np.random.default_rng(11), {}
    for _ in range(4000):
        tags, _ = ids(buf.sample(2, rng, prioritized=True, temperature=1.0))
        for row in tags:  # 3 threads: 12,000 pairs
            key = tuple(sorted(int(t) for t in row))
            counts[key] = counts.get(key, 0) + 1
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        exact = p[i] * p[j] / (1 - p[i]) + p[j] * p[i] / (1 - p[j])
        assert abs(counts.get((i, j), 0) / 12000 - exact) < 4 * np.sqrt(0.25 / 12000), (i, j, exact)
    # drawing the top 2 of log p without noise would always give {1, 2}; with the noise {0, 1} is common
    assert counts[(0, 1)] > 300  # P({0, 1}) = 0.053: about 640 of 12,000


def test_learn_leaves_the_autoreset_rows_out(cartpole):
    # Two batches that differ only on a NEXT_STEP reset row (valid = False) must give the same update.
    config = a2cer.preset_config("CartPole-v1", nenvs=3, ent_coef=0.01)
    rng = np.random.default_rng(0)
    batch = Trajectories.zeros(3, 2, 4, cartpole)
    batch.obs[:] = rng.normal(size=batch.obs.shape)
    batch.actions[:] = rng.integers(0, 2, batch.actions.shape)
    batch.returns[:] = rng.normal(size=batch.returns.shape)
    batch.valid[:] = True
    batch.valid[1, 0, 2] = False
    other = Trajectories(**{k: v.copy() for k, v in batch.arrays().items()})
    other.obs[1, 0, 2] += 50.0
    other.actions[1, 0, 2] = 1 - other.actions[1, 0, 2]
    other.returns[1, 0, 2] = 1e3
    params = []
    for b in (batch, other):
        envs, model = a2cer.build(config, np.random.default_rng(1))
        envs.close()
        a2cer.learn(model, a2cer.make_optimizer(model, config), cartpole, b, config)
        params.append(model.flat_params.copy())
    np.testing.assert_array_equal(params[0], params[1])


def test_a_batch_of_autoreset_steps_alone_makes_no_update(cartpole, tmp_path):
    # --nsteps 1: after an episode end a thread's one step is its autoreset step; with every thread there, the
    # batch has no step to learn from (the loss's mean over 0 rows divided by zero).
    config = Config(nenvs=3, nsteps=1, rms_tf_like=True)  # RMSProp's average starts at 1: a zero step would decay it
    envs, model = a2cer.build(config, np.random.default_rng(0))
    envs.close()
    opt = a2cer.make_optimizer(model, config)
    params, state = model.flat_params.copy(), opt.state["all"].copy()
    stats = a2cer.learn(model, opt, cartpole, Trajectories.zeros(3, 1, 1, cartpole), config)  # valid all False
    np.testing.assert_array_equal(model.flat_params, params)
    np.testing.assert_array_equal(opt.state["all"], state)
    assert set(stats) == {"loss", "policy_loss", "value_loss", "entropy", "explained_variance", "grad_norm"}
    assert all(np.isnan(v) for v in stats.values())
    summary = a2cer.train(Config(nenvs=1, nsteps=1, total_steps=300, quiet=True, logdir=str(tmp_path / "r")))
    assert summary["steps"] == 300 and summary["episodes"] > 0  # one thread: an autoreset-only batch per episode


def test_minibatch_always_holds_the_latest_trajectory_first(cartpole):
    config = Config(buffer=3, sample=2)
    buf = ReplayBuffer(3, 3, 2, cartpole)
    rng = np.random.default_rng(0)
    for tag in range(6):
        latest = tagged(cartpole, 3, 2, tag)
        tags, _ = ids(a2cer.minibatch(latest, buf, rng, config))
        buf.add(latest)
        assert (tags[:, 0] == tag).all()  # Sec. III-B: the latest trajectory is always sampled
        assert tags.shape[1] == 1 + min(tag, 2)
        assert (tags[:, 1:] < tag).all() and (tags[:, 1:] >= tag - 3).all()  # past ones, from the last 3
    assert a2cer.minibatch(latest, None, rng, Config()) is latest  # --buffer 0: on-policy A2C


def test_an_update_replays_past_trajectories_distinct_from_the_latest(monkeypatch, tmp_path):
    # buffer = sample = 3: every stored trajectory is replayed, so adding the latest before the draw would put it
    # in the batch twice (and drop the oldest); update_once adds it after.
    config = a2cer.resolve(a2cer.preset_config(nenvs=2, nsteps=4, buffer=3, sample=3, logdir=str(tmp_path / "r")))
    run, batches, learn = a2cer.start_run(config), [], a2cer.learn

    def learn_and_keep(model, opt, envs, batch, *args):
        batches.append(batch.obs.copy())  # a copy: update 1's batch is run.seg, which later updates refill
        return learn(model, opt, envs, batch, *args)

    monkeypatch.setattr(a2cer, "learn", learn_and_keep)
    latest = []
    for _ in range(6):
        a2cer.update_once(run)
        latest.append(run.seg.obs[:, 0].copy())  # (N, T + 1, obs_dim)
    run.envs.close()
    assert [obs.shape[1] for obs in batches] == [1, 2, 3, 4, 4, 4]  # 1 + min(3, stored)
    for u, obs in enumerate(batches):  # (N, M, T + 1, obs_dim)
        np.testing.assert_array_equal(obs[:, 0], latest[u])  # Sec. III-B: the latest, first
        for thread in range(2):  # the past ones: one each of the (up to) 3 updates before, none the latest
            past = sorted(next(v for v in range(u) if np.array_equal(o, latest[v][thread])) for o in obs[thread, 1:])
            assert past == list(range(max(0, u - 3), u))


def test_minibatch_samples_by_priority_when_asked(cartpole):
    # Past first returns G = 0, 100, 0: at temperature 0.01 the softmax picks G = 100 every time; uniformly
    # it is picked about a third of the time.
    rng, picked = np.random.default_rng(0), {True: [], False: []}
    for prioritized in (True, False):
        config = Config(buffer=3, sample=1, prioritized=prioritized, temperature=0.01)
        for _ in range(30):
            buf = ReplayBuffer(3, 3, 2, cartpole)
            for tag, g in enumerate([0.0, 100.0, 0.0]):
                buf.add(tagged(cartpole, 3, 2, tag, first_return=g))
            picked[prioritized] += ids(a2cer.minibatch(tagged(cartpole, 3, 2, 9), buf, rng, config))[0][:, 1].tolist()
    assert picked[True] == [1] * 90
    assert 15 < picked[False].count(1) < 45  # 90 uniform draws of 3: 30 expected, sd 4.5


# --- Environments: NEXT_STEP autoreset, truncation, clipping -----------------------------------


def test_next_step_reset_is_flagged_and_gives_reward_zero():
    envs = Envs("CartPole-v1", 2, seed=0)
    envs.reset()
    for _ in range(100):
        step = envs.step(np.zeros(2, dtype=np.int64))  # always push left: falls within ~10 steps
        if step.terminated.any():
            break
    assert step.terminated.any() and not step.reset_step.any()
    ended = step.terminated
    assert [e[2] for e in step.episodes] == list(np.flatnonzero(ended))
    nxt = envs.step(np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(nxt.reset_step, ended)
    assert (nxt.reward[ended] == 0).all() and (np.abs(nxt.obs[ended]) <= 0.05).all()  # a fresh episode
    envs.close()


def test_time_limit_is_a_truncation_with_episode_stats():
    envs = Envs("MountainCar-v0", 2, seed=0)
    envs.reset()
    for t in range(200):
        step = envs.step(np.ones(2, dtype=np.int64))  # doing nothing never reaches the flag
        assert step.truncated.all() == (t == 199) and not step.terminated.any()
    assert sorted(step.episodes) == [(-200.0, 200, 0), (-200.0, 200, 1)]
    envs.close()


def test_gaussian_actions_are_clipped_before_stepping_but_stored_unclipped():
    envs = Envs("InvertedPendulum-v5", 2, seed=0)
    sent = []
    real_step = envs.env.step
    envs.env.step = lambda a: (sent.append(a.copy()), real_step(a))[1]
    rng = np.random.default_rng(0)
    model = nets.ActorCritic(envs.obs_shape[0], "continuous", envs.action_dim, rng, log_std_init=3.0)
    seg = Trajectories.zeros(2, 1, 5, envs)
    a2cer.collect(envs, model, rng, envs.reset(), seg, 0)
    assert np.abs(seg.actions).max() > 3.0  # exp(3) = 20: samples far outside [-3, 3]
    assert np.abs(np.array(sent)).max() <= 3.0
    np.testing.assert_allclose(np.array(sent), np.clip(seg.actions[:, 0].transpose(1, 0, 2), -3, 3))
    envs.close()


def test_running_mean_std_matches_numpy_and_freezes():
    rng = np.random.default_rng(0)
    envs = Envs("CartPole-v1", 2, seed=0, norm_obs=True)
    batches = [rng.normal(3.0, 2.0, (50, 4)) for _ in range(4)]
    for b in batches:
        envs.update_obs_stats(b)
    allx = np.concatenate(batches)
    np.testing.assert_allclose(envs.obs_rms.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(envs.obs_rms.var, allx.var(0), rtol=1e-4)
    envs.training = False
    envs.update_obs_stats(rng.normal(size=(50, 4)))
    np.testing.assert_allclose(envs.obs_rms.mean, allx.mean(0), rtol=1e-5)
    envs.close()


# --- Runs: outputs, determinism, learning, the command line ------------------------------------


def short_config(tmp_path, name, **kw):
    base = dict(total_steps=4000, log_interval=10, quiet=True, logdir=str(tmp_path / name))
    return a2cer.preset_config(kw.pop("env", "CartPole-v1"), **{**base, **kw})


def model_arrays(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files if k not in ("config", "seconds")}  # seconds: the wall time


def monitor_returns(run_dir):
    rows = open(os.path.join(run_dir, "monitor.csv")).read().splitlines()[2:]
    return [(r.split(",")[0], r.split(",")[3], r.split(",")[4]) for r in rows]


@pytest.mark.parametrize("replay", [{}, {"buffer": 4, "sample": 2, "prioritized": True, "correction": "vtrace"}])
def test_same_seed_same_numbers(tmp_path, replay):
    a = a2cer.train(short_config(tmp_path, "a", seed=3, **replay))
    b = a2cer.train(short_config(tmp_path, "b", seed=3, **replay))
    assert a["episodes"] > 20
    assert monitor_returns(a["logdir"]) == monitor_returns(b["logdir"])
    ma, mb = model_arrays(a["model"]), model_arrays(b["model"])
    assert ma.keys() == mb.keys()
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
    c = a2cer.train(short_config(tmp_path, "c", seed=4, **replay))
    assert monitor_returns(c["logdir"]) != monitor_returns(a["logdir"])


def test_worker_processes_step_the_same_envs_as_this_process():
    rng = np.random.default_rng(0)
    local, workers = Envs("InvertedPendulum-v5", 3, seed=5), Envs("InvertedPendulum-v5", 3, seed=5, workers=True)
    np.testing.assert_array_equal(local.reset(), workers.reset())
    resets = 0
    for _ in range(40):  # random actions topple the pendulum: episode ends and autoresets happen
        actions = rng.uniform(-3, 3, (3, 1))
        a, b = local.step(actions), workers.step(actions)
        for field in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name), err_msg=field.name)
        resets += int(a.reset_step.sum())
    assert resets > 0 and type(workers.env).__name__ == "AsyncVectorEnv"
    local.close()
    workers.close()


def test_training_with_worker_processes_gives_the_same_model(tmp_path):
    kw = dict(env="InvertedPendulum-v5", total_steps=1600, buffer=2, sample=1)
    a = a2cer.train(short_config(tmp_path, "local", workers=False, **kw))
    b = a2cer.train(short_config(tmp_path, "workers", workers=True, **kw))
    assert monitor_returns(a["logdir"]) == monitor_returns(b["logdir"]) and a["episodes"] > 10
    ma, mb = model_arrays(a["model"]), model_arrays(b["model"])
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)


def test_the_first_lines_name_the_sampling_and_say_when_no_preset_applies(capsys):
    # A prioritised run printed "buffer 10, sample 5" alone; an env without a preset (or a mistyped Atari id such as
    # ALE/Pong-v5) trained on --help's defaults without a word.
    for overrides, shown, missing in (
        ({"buffer": 10, "sample": 5, "prioritized": True, "temperature": 10.0},
         "sample 5, prioritized (temperature 10)", "no preset"),
        ({"env": "Acrobot-v1"}, "no preset for Acrobot-v1: the defaults of --help (presets: CartPole-v1,",
         "preset for"),
        ({"preset": "none"}, "A2CER on CartPole-v1", "preset"),
    ):  # fmt: skip
        config = a2cer.resolve(a2cer.preset_config(**overrides))
        cli.print_start(config, cli.as_flags(cli.preset_settings(config.env, config.preset)), None, 0)
        out = capsys.readouterr().out
        assert shown in out and missing not in out.replace(shown, ""), (overrides, out)


@pytest.mark.parametrize("eta, shown", [(10_170, "ETA   2h49m"), (1_830, "ETA   1830s")])
def test_the_progress_line_gives_hours_and_minutes_past_an_hour(capsys, eta, shown):
    # 10M frames of Pong showed "ETA  10153s". 10,000 steps in 100 s: 100 steps/s, so eta * 100 steps are left.
    progress = cli.ProgressLine(10_000 + eta * 100, quiet=False)
    progress.t0 = time.time() - 100.0
    progress.show(10_000, collections.deque([1.0]), force=True)
    assert capsys.readouterr().out.rstrip("\n").endswith(shown)


def test_cli_run_writes_the_four_outputs_and_eval_reads_them(tmp_path):
    logdir = tmp_path / "run"
    cmd = [sys.executable, os.path.join(ROOT, "a2cer.py"), "--env", "CartPole-v1", "--buffer", "2", "--sample", "1"]
    cmd += ["--total-steps", "3000", "--log-interval", "20", "--logdir", str(logdir)]
    two_blas_threads = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}  # a value in the environment wins
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=two_blas_threads)
    assert out.returncode == 0, out.stderr
    assert "preset for CartPole-v1" in out.stdout and "replay storage" in out.stdout
    lines = (logdir / "monitor.csv").read_text().splitlines()
    head = json.loads(lines[0][1:])
    assert head["env_id"] == "CartPole-v1" and head["t_start"] > 1e9
    assert lines[1] == "r,l,t,thread,step"
    rows = [line.split(",") for line in lines[2:]]
    assert rows and all(len(r) == 5 and float(r[0]) == int(r[1]) for r in rows)  # CartPole: return = length
    assert {int(r[3]) for r in rows} <= set(range(8))
    steps = [int(r[4]) for r in rows]
    assert steps == sorted(steps) and steps[-1] <= 3000
    progress = (logdir / "progress.csv").read_text().splitlines()
    assert progress[0].split(",") == runs.PROGRESS_FIELDS
    assert len(progress) == 1 + 3000 // 40 // 20 + 1  # every 20 updates and the last one
    config = json.loads((logdir / "config.json").read_text())
    assert config["config"]["buffer"] == 2 and config["config"]["nenvs"] == 8 and config["preset"]["nenvs"] == 8
    assert {"numpy", "gymnasium", "mujoco", "ale-py", "blas_core", "git_commit"} <= config.keys()
    assert config["blas_threads"]["OPENBLAS_NUM_THREADS"] == "2" and config["blas_threads"]["MKL_NUM_THREADS"]
    summary = json.loads((logdir / "summary.json").read_text())
    phases = summary["seconds_by_phase"]
    assert list(phases) == list(a2cer.PHASES) and all(v > 0 for v in phases.values())
    assert sum(phases.values()) <= summary["seconds"] <= summary["seconds_total"]  # one part: nearly equal
    assert summary["seconds_total"] - summary["seconds"] < 5  # only the start before the first update differs
    ev = run_cli("--load", str(logdir / "model.npz"), "--eval", "3")
    assert ev.returncode == 0, ev.stderr
    assert "over 3 episodes" in ev.stdout


# The fast learner of the CartPole preset's tuning (constant lr, PyTorch's RMSProp): it leaves a random
# policy's return far behind within 30k steps, where the preset (TensorFlow's RMSProp, lr decaying over
# 500k steps) needs about 200k; the full preset's result lives in docs/results.md.
FAST = dict(lr_schedule="constant", rms_tf_like=False, total_steps=30000, log_interval=1000)


def test_learning_cartpole(tmp_path):
    """A fixed seed and 30k steps: a random policy averages about 22, broken learning stays near it."""
    summary = a2cer.train(short_config(tmp_path, "learn", seed=1, **FAST))
    assert summary["return_mean_100"] > 120


def test_learning_cartpole_with_replay(tmp_path):
    config = short_config(tmp_path, "learn", seed=1, buffer=10, sample=5, **FAST)
    assert a2cer.train(config)["return_mean_100"] > 120


@pytest.mark.parametrize("env", ["InvertedPendulum-v5", "Hopper-v5", "HalfCheetah-v5", "Humanoid-v5"])
def test_mujoco_envs_train_a_few_updates(tmp_path, env):
    summary = a2cer.train(short_config(tmp_path, "r", env=env, total_steps=240, buffer=2, sample=1))
    assert summary["steps"] == 240 and summary["updates"] == 240 // (a2cer.preset_config(env).nenvs * 5)
    with np.load(summary["model"]) as data:
        assert all(np.isfinite(data[k]).all() for k in data.files if k.startswith("param/"))


def test_mujoco_smoke(tmp_path):
    summary = a2cer.train(short_config(tmp_path, "ip", env="InvertedPendulum-v5", total_steps=800, buffer=2, sample=1))
    assert summary["steps"] == 800
    config = json.load(open(os.path.join(summary["logdir"], "config.json")))["config"]
    assert config["norm_obs"] is True  # on by default for MuJoCo
    extra = model_arrays(summary["model"])
    assert extra["obs_rms/mean"].shape == (4,) and np.abs(extra["obs_rms/mean"]).sum() > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "CartPol-v1"], "unknown environment id 'CartPol-v1'; did you mean CartPole-v1"),
        (["--buffer", "3", "--sample", "5"], "--sample 5 is larger than --buffer 3"),
        (["--sample", "2"], "--sample 2 is larger than --buffer 0"),
        (["--buffer", "3"], "replays nothing"),
        (["--gamma", "1.5"], "--gamma must be in (0, 1]"),
        (["--nenvs", "0"], "--nenvs must be positive"),
        (["--prioritized"], "need replay"),
        (["--load", "nope.npz"], "checkpoint nope.npz does not exist"),
        (["--eval", "3", "--load", "nope.npz"], "checkpoint nope.npz does not exist"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    out = run_cli(*args, "--logdir", str(tmp_path / "run"), cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_existing_logdir_is_not_overwritten(tmp_path):
    a2cer.train(short_config(tmp_path, "run", total_steps=400))
    before = (tmp_path / "run" / "monitor.csv").read_text()
    out = run_cli("--env", "CartPole-v1", "--total-steps", "400", "--logdir", str(tmp_path / "run"))
    assert out.returncode == 2 and "already holds a run" in out.stderr
    assert (tmp_path / "run" / "monitor.csv").read_text() == before


def test_every_config_field_has_help():
    docs = cli.field_docs(Config)
    assert set(docs) == {f for f in Config.__dataclass_fields__}
    assert all(len(d) > 10 for d in docs.values())
    help_text = run_cli("--help").stdout
    for flag in ("--env", "--buffer", "--sample", "--prioritized", "--nenvs", "--nsteps", "--total-steps", "--seed"):
        assert flag in help_text
    for flag in ("--lr", "--gamma", "--ent-coef", "--vf-coef", "--max-grad-norm", "--hidden", "--arch", "--norm-obs"):
        assert flag in help_text
    for flag in ("--norm-reward", "--logdir", "--save", "--load", "--eval", "--quiet", "--correction"):
        assert flag in help_text


@pytest.mark.parametrize(
    "env", [pytest.param(e, marks=needs_ale) if "NoFrameskip" in e else e for e in sorted(cli.PRESETS)]
)
def test_each_paper_env_resolves_to_its_preset(env):
    config = a2cer.resolve(a2cer.preset_config(env))
    for key, value in EXPECTED_PRESETS[env].items():  # typed from each preset's source, not read from cli.py
        assert getattr(config, key) == value, (env, key)
    assert a2cer.preset_config(env, nenvs=3).nenvs == 3  # an explicit flag wins
    assert a2cer.preset_config(env, preset="none") == a2cer.Config(env=env, preset="none")  # the defaults alone


# Settings each preset must give, from the sources named in cli.PRESETS (RL Zoo, Tianshou, baselines, our tuning).
MUJOCO = {"gae_lambda": 0.95, "lr_schedule": "linear", "norm_obs": True, "norm_reward": True, "ent_coef": 0.0}
ATARI = {"arch": "shared", "hidden": (512,), "rms_tf_like": True, "total_steps": 2_500_000}  # 10M frames
EXPECTED_PRESETS = {
    "CartPole-v1": {
        "nenvs": 8,
        "ent_coef": 0.0,
        "lr": 7e-4,
        "lr_schedule": "linear",
        "rms_tf_like": True,
        "total_steps": 500_000,
        "norm_obs": False,
    },
    "MountainCar-v0": {"nenvs": 16, "ent_coef": 0.0, "norm_obs": True, "norm_reward": True},
    "InvertedPendulum-v5": {
        "nenvs": 8,
        "lr": 3e-3,
        "lr_schedule": "linear",
        "ent_coef": 0.0,
        "norm_obs": True,
        "total_steps": 300_000,
    },
    "Hopper-v5": {**MUJOCO, "log_std_init": 0.0, "lr": 1e-3, "nenvs": 16, "total_steps": 1_000_000},
    "HalfCheetah-v5": {**MUJOCO, "log_std_init": -0.5, "nenvs": 4, "total_steps": 1_000_000},
    "Humanoid-v5": {**MUJOCO, "log_std_init": -0.5, "nenvs": 16, "total_steps": 2_000_000},
    "PongNoFrameskip-v4": {**ATARI, "fire_reset": False},
    "BreakoutNoFrameskip-v4": {**ATARI, "fire_reset": True},
    "BeamRiderNoFrameskip-v4": {**ATARI, "fire_reset": True},
}

# OpenAI baselines' a2c.learn() defaults (baselines/a2c/a2c.py), with its default MLP for vector observations
# (baselines/common/models.py: mlp(num_layers=2, num_hidden=64, activation=tf.tanh), shared by pi and vf).
BASELINES_A2C_LEARN = {
    "nenvs": 16, "nsteps": 5, "lr": 7e-4, "lr_schedule": "linear", "lr_decay_start": 0, "rms_alpha": 0.99,
    "rms_eps": 1e-5, "rms_tf_like": True, "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5, "gamma": 0.99,
    "gae_lambda": 1.0, "arch": "shared", "hidden": (64, 64), "activation": "tanh", "norm_obs": False,
    "norm_reward": False, "log_std_init": 0.0,
}  # fmt: skip


@pytest.mark.parametrize("env", ["CartPole-v1", "Hopper-v5", "HalfCheetah-v5"])
def test_preset_paper_is_baselines_a2c_learn_defaults_exactly(env):
    config = a2cer.resolve(a2cer.preset_config(env, preset="paper"))
    for key, value in BASELINES_A2C_LEARN.items():
        assert getattr(config, key) == value, (env, key)
    rng = np.random.default_rng(0)
    envs, model = a2cer.build(config, rng)
    envs.close()
    opt = a2cer.make_optimizer(model, config)
    assert all(k.startswith(("trunk.", "pi_head", "v_head", "log_std")) for k in model.params)  # one shared trunk
    assert np.all(opt.state["all"] == 1.0)  # TensorFlow's RMSProp: the accumulator starts at 1
    n = 1000
    lrs = [a2cer.learning_rate(config, u, n) for u in (1, n // 2 + 1, n)]
    assert lrs == pytest.approx([7e-4, 3.5e-4, 7e-7])  # linearly to 0 over the run


def test_a_config_made_without_its_preset_records_none(tmp_path):
    summary = a2cer.train(a2cer.Config(env="CartPole-v1", total_steps=400, quiet=True, logdir=str(tmp_path / "r")))
    doc = json.loads((tmp_path / "r" / "config.json").read_text())
    assert doc["preset"] == {} and summary["steps"] == 400  # Config(...) alone applies no preset


@needs_ale
def test_preset_paper_on_atari_keeps_the_cnn_and_fire():
    config = a2cer.preset_config("BreakoutNoFrameskip-v4", preset="paper")
    assert (config.hidden, config.arch, config.lr_schedule, config.fire_reset) == ((512,), "shared", "linear", True)
    assert config.total_steps == a2cer.Config.total_steps  # not the env preset's 2.5M: the lr decays over 1M


def test_presets_cover_the_papers_envs():
    paper = {"CartPole-v1", "MountainCar-v0", "InvertedPendulum-v5", "Hopper-v5", "HalfCheetah-v5", "Humanoid-v5"}
    assert paper <= set(cli.PRESETS)


def test_cli_records_the_preset_and_the_override(tmp_path):
    out = run_cli("--env", "Hopper-v5", "--total-steps", "160", "--ent-coef", "0.02", "--logdir", str(tmp_path / "r"))
    assert out.returncode == 0, out.stderr
    assert "preset for Hopper-v5" in out.stdout
    doc = json.loads((tmp_path / "r" / "config.json").read_text())
    given = {k: v for k, v in cli.PRESETS["Hopper-v5"].items() if k != "ent_coef"}  # the flag overrode ent_coef
    assert doc["preset"] == given and doc["config"]["preset"] == "env"
    assert doc["config"]["ent_coef"] == 0.02 and doc["config"]["gae_lambda"] == 0.95
    out = run_cli("--env", "Hopper-v5", "--preset", "paper", "--total-steps", "160", "--logdir", str(tmp_path / "p"))
    assert out.returncode == 0, out.stderr
    assert "--rms-tf-like" in out.stdout  # the run prints the settings it got, as flags
    doc = json.loads((tmp_path / "p" / "config.json").read_text())
    assert doc["config"]["preset"] == "paper" and doc["preset"]["arch"] == "shared"
    assert doc["config"]["norm_obs"] is False and doc["config"]["gae_lambda"] == 1.0


def test_learning_rate_schedules():
    assert a2cer.learning_rate(Config(lr=0.01), 7, 10) == 0.01
    linear = Config(lr=0.01, lr_schedule="linear")
    lrs = [a2cer.learning_rate(linear, u, 4) for u in range(1, 5)]
    np.testing.assert_allclose(lrs, [0.01, 0.0075, 0.005, 0.0025])
    # a late decay: constant for the first 40 of 100 env steps (4 updates of 2 envs x 5 steps), then linear
    late = Config(lr=0.01, lr_schedule="linear", nenvs=2, nsteps=5, lr_decay_start=40)
    lrs = [a2cer.learning_rate(late, u, 10) for u in range(1, 11)]
    np.testing.assert_allclose(lrs, [0.01] * 5 + [0.01 * k / 6 for k in (5, 4, 3, 2, 1)])
    # a start at or past the end keeps the lr constant (a --resume with more --total-steps reaches it)
    assert {a2cer.learning_rate(dataclasses.replace(late, lr_decay_start=100), u, 10) for u in range(1, 11)} == {0.01}
    with pytest.raises(a2cer.InputError, match="add --lr-schedule linear"):
        cli.validate(Config(lr_decay_start=40))
    with pytest.raises(a2cer.InputError, match="--lr-decay-start must be 0 or more"):
        cli.validate(dataclasses.replace(late, lr_decay_start=-1))


def test_bench_json_keys():
    cmd = [sys.executable, os.path.join(ROOT, "bench.py"), "--env", "CartPole-v1", "--json"]
    out = subprocess.run([*cmd, "--repeats", "1", "--seconds", "0.05"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    keys = {"env", "nenvs", "nsteps", "raw_sps", "a2c_sps", "replay_sps", "a2c_ratio", "replay_ratio", "peak_rss_mb"}
    assert keys <= result.keys()
    assert result["env"] == "CartPole-v1" and result["nenvs"] == 16 and result["nsteps"] == 5
    assert result["a2c_ratio"] == pytest.approx(result["a2c_sps"] / result["raw_sps"])
    assert result["blas_core"] == runs.blas_core()  # the speed's BLAS kernels, as a run's config.json names them
    parts = result["replay_breakdown"]
    assert set(parts) == set(a2cer.PHASES) and sum(parts.values()) == pytest.approx(1.0)
    assert parts["replay sampling"] > 0 and result["a2c_breakdown"]["env stepping"] > 0


KEPT_MEMORY_SCRIPT = """
import resource, sys
import numpy as np
import nets
import runs

def faults(make):  # page faults of the 2nd to 4th time an array is made, filled and freed
    counts = []
    for _ in range(4):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        make()
        counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return max(counts[1:])

def big():
    np.ones(2**24, dtype=np.float32)  # 64 MiB: over the largest threshold at which glibc maps a block afresh

def update():  # a CNN forward and backward pass at 128 observations: the first layer's im2col matrix is 52 MB
    model = nets.ActorCritic((84, 84, 4), "discrete", 6, np.random.default_rng(0), (512,), "shared", "relu",
                             dtype=np.float32)
    obs = np.random.default_rng(1).integers(0, 256, (128, 84, 84, 4), dtype=np.uint8)
    head, values = model.forward(obs)
    model.backward(head, values)
    return head.tobytes() + values.tobytes() + model.flat_grads.tobytes()

default_faults, default_numbers = faults(big), update()
assert runs.keep_freed_memory()
print(default_faults, faults(big), default_numbers == update() == update())
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc")
def test_kept_memory_spares_the_page_faults_and_changes_no_number():
    """keep_freed_memory: a large block freed and made again is no longer zeroed by the kernel page by page, and
    the CNN's gradients at 128 observations (blocks from the heap, not fresh maps) are the same bits."""
    out = subprocess.run([sys.executable, "-c", KEPT_MEMORY_SCRIPT], capture_output=True, text=True, timeout=120,
                         cwd=ROOT)  # fmt: skip
    assert out.returncode == 0, out.stderr
    default_faults, kept_faults, same = out.stdout.split()
    assert int(default_faults) >= 16 and int(kept_faults) <= 2, out.stdout  # 64 MiB: 32 huge pages or 16,384 small
    assert same == "True"


def test_bench_cnn_counts_the_products_the_layers_compute():
    """bench.py --cnn's GFLOP/s rest on matmul_shapes: they must be the shapes of the arrays each layer multiplies."""
    import bench

    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (3, 84, 84, 4)).astype(np.float32)
    products = 0
    for layer in nets.cnn((84, 84, 4), rng, dtype=np.float32).layers:
        out = layer.forward(x)
        forward, backward = bench.matmul_shapes(layer, x, out)
        if isinstance(layer, nets.Conv2d):
            assert forward == ((*layer.cols.shape, out.shape[3]),)
        if isinstance(layer, (nets.Conv2d, nets.Linear)):
            products += 1
            m, k, n = forward[0]
            assert m * n == out.size and k * n == layer.params["W"].size
            assert backward[0] == (k, m, n) and len(backward) == (2 if layer.input_grad else 1)
            assert (layer.backward(np.ones_like(out)) is None) == (not layer.input_grad)
        x = out
    assert products == 4  # three convolutions and the dense 512
    rows = bench.bench_cnn(batch=2, repeats=1, seconds=0.0)
    assert [r["layer"].split()[1] for r in rows][:2] == ["Conv2d", "ReLU"] and len(rows) == 9
    assert all(r["forward ms"] > 0 and r["backward ms"] > 0 for r in rows)
    assert rows[0]["forward gflops"] == 2 * 2 * 20 * 20 * 8 * 8 * 4 * 32 and rows[1]["forward matmul ms"] is None


def test_eval_records_an_animated_gif(tmp_path):
    summary = a2cer.train(short_config(tmp_path, "run", total_steps=800))
    gif = tmp_path / "policy.gif"
    out = run_cli("--load", summary["model"], "--eval", "1", "--record", str(gif))
    assert out.returncode == 0, out.stderr
    assert f"wrote {gif}" in out.stdout
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    steps = int(out.stdout.split("one episode of ")[-1].split()[0])  # CartPole: the return of that episode
    from PIL import Image

    with Image.open(gif) as image:  # every 2nd frame drawn, repeated ones merged by Pillow
        assert steps > 3 and 1 < image.n_frames <= steps // 2 + 1
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
    no_eval = run_cli("--load", summary["model"], "--record", str(gif))
    assert no_eval.returncode == 2 and "--record goes with --eval" in no_eval.stderr


def test_a_mujoco_gif_renders_without_a_display(tmp_path):
    summary = a2cer.train(short_config(tmp_path, "ip", env="InvertedPendulum-v5", total_steps=400))
    gif = tmp_path / "ip.gif"
    headless = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL")}
    cmd = [
        sys.executable,
        os.path.join(ROOT, "a2cer.py"),
        "--load",
        summary["model"],
        "--eval",
        "1",
        "--record",
        str(gif),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=headless)
    assert out.returncode == 0, out.stderr
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")


# --- Corrections of replayed data: on-policy each is the paper's A2C update ------------------------------


@pytest.mark.parametrize("arch", ["separate", "shared"])  # shared: collect's own V(s_T) (the Atari path)
@pytest.mark.parametrize("correction, lam", [("vtrace", 1.0), ("recompute", 1.0), ("recompute", 0.9)])
def test_on_policy_every_correction_is_the_papers_update(correction, lam, arch):
    # A freshly collected segment and no replay: the behaviour policy and the critic are today's, so the
    # corrected update must be the uncorrected one (float64, to tell a real difference from rounding).
    # V-trace with lam < 1 matches only in its targets (tested above): IMPALA's policy term uses
    # r_s + gamma v_{s+1} - V(x_s), not the GAE advantage.
    config = a2cer.preset_config("CartPole-v1", nenvs=4, dtype="float64", ent_coef=0.01, gae_lambda=lam, arch=arch)
    params = []
    for target in ("none", correction):
        rng = np.random.default_rng(3)
        envs, model = a2cer.build(config, rng)
        seg = Trajectories.zeros(4, 1, 8, envs)
        collect_with_returns(envs, model, rng, envs.reset(), seg, config)
        opt = a2cer.make_optimizer(model, config)
        a2cer.learn(model, opt, envs, seg, dataclasses.replace(config, correction=target, buffer=1, sample=1))
        params.append(model.flat_params.copy())
        envs.close()
    np.testing.assert_allclose(params[1], params[0], rtol=0, atol=1e-12)


def loss_calls(monkeypatch):
    """Record the arguments of every nets.a2c_loss call (the loss itself still runs)."""
    calls, real_loss = [], nets.a2c_loss

    def recording(model, obs, actions, returns, **kw):
        calls.append({"returns": returns.copy(), **kw})
        return real_loss(model, obs, actions, returns, **kw)

    monkeypatch.setattr(nets, "a2c_loss", recording)
    return calls


def collect_with_returns(envs, model, rng, obs, seg, config):
    """``a2cer.collect`` and the returns ``update_once`` stores after it. -> (next observations, forward passes)."""
    obs, _, values, passes = a2cer.collect(envs, model, rng, obs, seg, 0)
    seg.returns[:, 0] = a2cer.nstep_returns(
        seg.rewards[:, 0], values, seg.terminated[:, 0], seg.truncated[:, 0], config.gamma, config.gae_lambda
    )
    return obs, passes


def collected(config, nenvs=4, nsteps=8):
    """A freshly collected segment: (envs, model, seg)."""
    rng = np.random.default_rng(3)
    envs, model = a2cer.build(config, rng)
    seg = Trajectories.zeros(nenvs, 1, nsteps, envs)
    collect_with_returns(envs, model, rng, envs.reset(), seg, config)
    return envs, model, seg


def test_vtrace_in_learn_weights_by_the_current_over_the_behaviour_policy(monkeypatch):
    # A behaviour policy e times likelier than the current one on every stored action: rho = exp(-1).
    # On-policy with lam .9 the targets are the lambda-returns of today's critic (the --gae-lambda passed on).
    config = a2cer.preset_config("CartPole-v1", nenvs=4, dtype="float64", correction="vtrace", gae_lambda=0.9)
    calls = loss_calls(monkeypatch)
    envs, model, seg = collected(config)
    on_policy = Trajectories(**{k: v.copy() for k, v in seg.arrays().items()})
    seg.logp += 1.0
    a2cer.learn(model, a2cer.make_optimizer(model, dataclasses.replace(config, lr=0.0)), envs, seg, config)  # no step
    np.testing.assert_allclose(calls[0]["weights"], np.exp(-1.0), rtol=1e-12)
    values = model.value(envs.normalize_obs(on_policy.obs).reshape(-1, 4)).reshape(4, 1, 9)  # (N, M, T + 1)
    a2cer.learn(model, a2cer.make_optimizer(model, config), envs, on_policy, config)
    lam_returns = nstep_returns(on_policy.rewards, values, on_policy.terminated, on_policy.truncated, 0.99, 0.9)
    np.testing.assert_allclose(calls[1]["returns"], lam_returns[on_policy.valid], rtol=1e-12)
    envs.close()


def test_a2c_learns_on_its_acting_passes_as_on_a_second_pass(monkeypatch):
    """A shared trunk's A2C update takes collect's forward passes for the loss's (no second pass over the batch)
    and steps the parameters as a second pass would; a batch with an autoreset row (another batch size) or a
    replayed trajectory (other parameters) runs its own. Bugs caught: the passes ignored (the speed lost), reused
    for a batch they are not, or reused with the caches of collect's V(s_T) pass."""
    config = a2cer.preset_config("CartPole-v1", nenvs=4, nsteps=5, arch="shared", dtype="float64")
    rng = np.random.default_rng(5)
    envs, model = a2cer.build(config, rng)
    seg, obs, forwards = Trajectories.zeros(4, 1, 5, envs), envs.reset(), []
    real_forward = model.forward
    monkeypatch.setattr(model, "forward", lambda x: forwards.append(len(x)) or real_forward(x))
    seen = set()
    while seen != {True, False}:  # a batch with every row valid, and one with an autoreset row
        obs, passes = collect_with_returns(envs, model, rng, obs, seg, config)
        assert len(passes) == 5 and forwards == 5 * [4]  # the acting passes, one per step
        start, forwards[:] = model.flat_params.copy(), []
        for reuse in (True, False):
            model.flat_params[...] = start
            a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg, config, passes if reuse else ())
            if reuse:
                stepped, calls = model.flat_params.copy(), list(forwards)
        every_row = bool(seg.valid.all())
        assert calls == ([] if every_row else [int(seg.valid.sum())]) and forwards == calls + [int(seg.valid.sum())]
        np.testing.assert_allclose(stepped, model.flat_params, rtol=1e-12, atol=1e-15)
        assert np.abs(stepped - start).max() > 1e-5
        seen.add(every_row)
        forwards.clear()
        if every_row:  # and beside a past trajectory, (N, 2, T): the loss runs its own pass
            a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg.concat(seg), config, passes)
            assert forwards == [40]
            forwards.clear()
    envs.close()


def test_learn_passes_the_configs_loss_weights(monkeypatch):
    config = a2cer.preset_config("CartPole-v1", nenvs=4, vf_coef=0.3, ent_coef=0.02)
    calls = loss_calls(monkeypatch)
    envs, model, seg = collected(config)
    a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg, config)
    assert (calls[0]["vf_coef"], calls[0]["ent_coef"]) == (0.3, 0.02)
    envs.close()


def test_collect_marks_exactly_the_steps_after_an_episode_end_as_autoreset_rows():
    config = a2cer.preset_config("CartPole-v1", nenvs=4)
    envs, _, seg = collected(config, nsteps=80)  # a random policy: CartPole episodes of about 20 steps
    done = (seg.terminated | seg.truncated)[:, 0]  # (N, T)
    assert done[:, :-1].sum() >= 8
    np.testing.assert_array_equal(seg.valid[:, 0, 1:], ~done[:, :-1])  # the NEXT_STEP row after each end
    assert seg.valid[:, 0, 0].all()  # the first step after reset() is a real one
    assert (seg.rewards[:, 0, 1:][done[:, :-1]] == 0).all()
    envs.close()


def test_a_resume_restores_the_generator_and_the_replay_buffer(tmp_path):
    config = a2cer.preset_config("CartPole-v1", buffer=4, sample=2, total_steps=4000, logdir=str(tmp_path), quiet=True)
    a2cer.train(config)
    run = a2cer.start_run(a2cer.resolve(dataclasses.replace(config, resume=True, total_steps=8000)))
    try:
        with np.load(tmp_path / "model.npz") as data:
            assert run.rng.bit_generator.state == json.loads(str(data["rng"]))
            assert (run.step, run.update) == (4000, 100) and run.replay.size == 4
            for k, v in run.replay.data.arrays().items():
                np.testing.assert_array_equal(v, data[f"replay/{k}"], err_msg=k)
            assert run.replay.pos == int(data["replay/pos_size"][0])
            assert run.replay.data.rewards.any()  # a filled buffer, not the zeros of a fresh one
    finally:
        run.envs.close()


def test_recompute_moves_the_target_by_the_critics_change_at_the_bootstrap(monkeypatch):
    # lam = 1 and no episode end in the segment: R_0 = sum gamma^i r_i + gamma^T V(s_T), so re-bootstrapping
    # a stored trajectory with a changed critic moves its first target by exactly gamma^T (V_new - V_old)(s_T).
    config = a2cer.preset_config("CartPole-v1", nenvs=2, nsteps=5, dtype="float64", correction="recompute")
    rng = np.random.default_rng(0)
    envs, model = a2cer.build(config, rng)
    seg = Trajectories.zeros(2, 1, 5, envs)
    collect_with_returns(envs, model, rng, envs.reset(), seg, config)
    assert not (seg.terminated | seg.truncated).any()
    model.params["v_head.b"][...] += 0.75  # another critic: every value 0.75 higher
    calls = loss_calls(monkeypatch)
    a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg, config)
    shift = calls[0]["returns"].reshape(2, 5)[:, 0] - seg.returns[:, 0, 0]  # (N,): step 0 of each thread
    np.testing.assert_allclose(shift, 0.99**5 * 0.75, rtol=1e-12)
    envs.close()


@pytest.mark.parametrize("field, value", [("correction", "retrace"), ("preset", "zoo"), ("arch", "dense")])
def test_a_config_from_python_with_a_choice_that_does_not_exist_is_refused(field, value):
    # argparse refuses these on the command line; a Config built in Python reaches validate directly
    with pytest.raises(a2cer.InputError, match=f"--{field} must be one of .*, got '{value}'"):
        cli.validate(dataclasses.replace(Config(buffer=2, sample=1), **{field: value}))


# From a review of which bugs the suite would miss (each test fails with the bug it names).


def test_a_resume_restores_the_optimizer_the_statistics_and_reseeds_the_envs(tmp_path, monkeypatch):
    # Bugs caught: RMSProp's accumulator or the obs / return statistics left fresh on resume (training goes on
    # from other state, silently), and a resumed run replaying its first episodes (envs seeded as at the start).
    saved, real_save = {}, runs.save_checkpoint

    def keeping_a_copy(run):
        real_save(run)
        saved.update(opt=run.opt.state["all"].copy(), params=run.model.flat_params.copy(), update=run.update)
        for name in ("obs_rms", "ret_rms"):
            rms = getattr(run.envs, name)
            saved[name] = (rms.mean.copy(), rms.var.copy(), rms.count)

    monkeypatch.setattr(runs, "save_checkpoint", keeping_a_copy)
    config = short_config(tmp_path, "ip", env="InvertedPendulum-v5", total_steps=1600, norm_reward=True, nenvs=4)
    a2cer.train(config)
    stored = runs.stored_settings(config.logdir, {})
    run = a2cer.start_run(a2cer.resolve(cli.config_from_dict(Config, stored, resume=True, total_steps=3200)))
    try:
        assert run.update == saved["update"] == 80
        np.testing.assert_array_equal(run.model.flat_params, saved["params"])
        np.testing.assert_array_equal(run.opt.state["all"], saved["opt"])
        assert not (saved["opt"] == 1.0).all()  # TensorFlow's RMSProp starts at 1: the state has moved
        for name in ("obs_rms", "ret_rms"):
            rms = getattr(run.envs, name)
            np.testing.assert_array_equal(rms.mean, saved[name][0], err_msg=name)
            np.testing.assert_array_equal(rms.var, saved[name][1], err_msg=name)
            assert rms.count == saved[name][2] > 1
        first = Envs("InvertedPendulum-v5", 4, seed=config.seed + 80).reset()
        np.testing.assert_array_equal(run.obs, first)  # seed + update: fresh episodes, not the first ones again
        assert not np.array_equal(run.obs, Envs("InvertedPendulum-v5", 4, seed=config.seed).reset())
    finally:
        run.envs.close()


def test_evaluation_acts_on_the_normalised_observations(tmp_path, monkeypatch):
    # Bug caught: --eval feeding raw observations to a network trained on normalised ones.
    summary = a2cer.train(short_config(tmp_path, "ip", env="InvertedPendulum-v5", total_steps=800))
    with np.load(summary["model"]) as data:
        mean, var = data["obs_rms/mean"], data["obs_rms/var"]
    seen, real_policy = [], nets.ActorCritic.policy

    def recording(self, obs):
        seen.append(obs.copy())
        return real_policy(self, obs)

    monkeypatch.setattr(nets.ActorCritic, "policy", recording)
    real_step, raw = Envs.step, []

    def keeping_raw(self, actions):
        result = real_step(self, actions)
        raw.append(result.obs.copy())
        return result

    monkeypatch.setattr(Envs, "step", keeping_raw)
    config, envs, model = a2cer.load_policy(summary["model"], 3, seed=5)
    first = envs.reset()
    returns = __import__("evaluation").evaluate(envs, model, 5)
    assert len(returns) == 5  # the quota: 2, 2, 1 episodes of the 3 envs
    z = np.clip((first - mean) / np.sqrt(var + 1e-8), -10.0, 10.0)  # envs.Envs.OBS_CLIP
    np.testing.assert_allclose(seen[0], z, rtol=1e-12)
    np.testing.assert_allclose(seen[1], np.clip((raw[0] - mean) / np.sqrt(var + 1e-8), -10.0, 10.0), rtol=1e-12)
    assert not np.allclose(seen[0], first)


def test_the_lr_schedule_reaches_the_optimizer(tmp_path, monkeypatch):
    # Bug caught: learning_rate() computed but never given to RMSProp (a linear schedule that stays constant).
    used, real_step = [], nets.RMSProp.step

    def recording(self, grads):
        used.append(self.lr)
        real_step(self, grads)

    monkeypatch.setattr(nets.RMSProp, "step", recording)
    a2cer.train(short_config(tmp_path, "lin", lr=1e-3, lr_schedule="linear", nenvs=2, nsteps=5, total_steps=40))
    np.testing.assert_allclose(used, [1e-3 * (1 - u / 4) for u in range(4)], rtol=1e-12)  # lr (1 - (u - 1) / n)


def test_learn_clips_the_gradient_norm_to_max_grad_norm():
    # Bug caught: clipping skipped (a large-return batch takes a full-size step). Returns of 1e3 give a gradient
    # norm far above 0.5; after learn the stored gradient has norm 0.5 exactly (to rounding).
    config = a2cer.preset_config("CartPole-v1", nenvs=4, dtype="float64", max_grad_norm=0.5)
    envs, model, seg = collected(config)
    seg.returns[:] = 1e3
    stats = a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg, config)
    assert stats["grad_norm"] > 100
    assert np.linalg.norm(model.flat_grads) == pytest.approx(0.5, rel=1e-6)
    envs.close()


def test_vtrace_advantages_reach_the_loss(monkeypatch):
    # Bug caught: learn() passing V-trace's targets but not its advantages (the loss would use R - V instead of
    # rho (r + gamma v_{s+1} - V)); off-policy with lam 0.9 the two differ.
    config = a2cer.preset_config("CartPole-v1", nenvs=4, dtype="float64", correction="vtrace", gae_lambda=0.9)
    envs, model, seg = collected(config)
    seg.logp[:] += 0.5 * np.random.default_rng(1).standard_normal(seg.logp.shape)  # another behaviour policy
    n, m, t = seg.rewards.shape  # the targets of the network before the update
    head, values = model.forward(envs.normalize_obs(seg.obs).reshape(-1, *envs.obs_shape))
    logp = model.dist(head.reshape(n, m, t + 1, -1)[:, :, :-1].reshape(n * m * t, -1)).log_prob(seg.actions.ravel())
    done = (seg.terminated, seg.truncated)
    vs, adv, rho = vtrace(seg.rewards, values.reshape(n, m, t + 1), *done, logp.reshape(n, m, t) - seg.logp, 0.99, 0.9)
    calls = loss_calls(monkeypatch)
    a2cer.learn(model, a2cer.make_optimizer(model, config), envs, seg, config)
    np.testing.assert_allclose(calls[0]["advantages"], adv[seg.valid], rtol=1e-12)
    assert not np.allclose(calls[0]["advantages"], (vs - values.reshape(n, m, t + 1)[:, :, :-1])[seg.valid])
    envs.close()


def test_explained_variance_against_numpy_and_a_perfect_critic():
    # Bug caught: a wrong explained variance in progress.csv (it is logged only): 1 - Var(R - V) / Var(R).
    model = nets.ActorCritic(4, "discrete", 2, np.random.default_rng(0), dtype=np.float64)
    obs, actions = np.random.default_rng(1).standard_normal((50, 4)), np.arange(50) % 2
    _, values = model.forward(obs)
    returns = values + np.random.default_rng(2).standard_normal(50)
    info = nets.a2c_loss(model, obs, actions, returns)
    assert info.explained_variance == pytest.approx(1 - np.var(returns - values) / np.var(returns), rel=1e-12)
    assert nets.a2c_loss(model, obs, actions, values.copy()).explained_variance == pytest.approx(1.0)


def test_observation_statistics_take_the_acted_steps_after_the_update(tmp_path, monkeypatch):
    # Bugs caught: the statistics updated before learn() (the update would normalise with other statistics than
    # acting and the stored log-probabilities used), or fed the bootstrap row s_T too (counted twice).
    config = a2cer.resolve(short_config(tmp_path, "cp", norm_obs=True, nenvs=4))
    run, events, acted = a2cer.start_run(config), [], []
    real_loss, real_stats = nets.a2c_loss, Envs.update_obs_stats

    def loss(*args, **kw):
        events.append(("loss", run.envs.obs_rms.count))
        return real_loss(*args, **kw)

    def stats(self, obs):
        events.append(("stats", self.obs_rms.count))
        acted.append(run.seg.obs[:, 0, :-1].reshape(-1, 4).copy())
        real_stats(self, obs)

    monkeypatch.setattr(nets, "a2c_loss", loss)
    monkeypatch.setattr(Envs, "update_obs_stats", stats)
    for _ in range(3):
        a2cer.update_once(run)
    counts = [1e-4, 1e-4 + 20, 1e-4 + 40]  # 4 threads x 5 steps a update, after a prior count of 1e-4
    assert events == [(e, pytest.approx(c)) for c in counts for e in ("loss", "stats")]
    every = np.concatenate(acted)  # (60, 4): the steps acted on, no s_T rows
    n, prior = len(every), 1e-4  # pooled with the prior (mean 0, variance 1, count 1e-4): plain sums, not Chan's
    mean = every.sum(0) / (n + prior)
    np.testing.assert_allclose(run.envs.obs_rms.mean, mean, rtol=1e-9)
    np.testing.assert_allclose(run.envs.obs_rms.var, (prior + (every**2).sum(0)) / (n + prior) - mean**2, rtol=1e-7)
    run.envs.close()
