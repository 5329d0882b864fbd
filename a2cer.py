"""A2CER: advantage actor-critic with experience replay (the paper's Algorithm 1), in plain NumPy.

    python a2cer.py --env CartPole-v1 --buffer 10 --sample 5     # A2C with replay (Sec. III-B)
    python a2cer.py --env CartPole-v1 --buffer 0                 # A2C, no replay (+ --preset paper: Sec. IV-A's)

The N "threads" of Algorithm 1 are the N members of a synchronous vector env (``envs.py``); they share
one network (``nets.py``), so "synchronize thread-specific parameters" is implicit. Each update:

1. every thread acts for ``t_max`` (``--nsteps``) steps, in lock-step: a trajectory may run on into the
   next episode, where Algorithm 1 stops at the terminal (the done flags cut R) -> ``collect``
2. R <- V(s_t) (0 at a terminal), R <- r_i + gamma R backwards, before step 3: the buffer stores each
   trajectory with "the return" (Sec. III-B)                 -> ``nstep_returns``, in ``update_once``
3. the latest trajectory plus ``--sample`` past ones per thread form the minibatch (Sec. III-B) -> ``minibatch``,
   then "Add the trajectory into replay buffer" (Algorithm 1 adds first: here never drawn twice) -> ``update_once``
4. the policy and value gradients of Algorithm 1 (with A2C's entropy bonus and clipping), averaged over the
   minibatch's steps, one RMSProp step ("Replay the mini-batch and update the network") -> ``learn``

``train`` is the loop around them (``train(preset_config("CartPole-v1", total_steps=20_000, logdir="runs/py"))``);
``runs.py`` writes the run files and checkpoints, ``lock.py`` locks the folder, ``cli.py`` has presets, checks, --help.
"""

from __future__ import annotations

import os

# BLAS threads, set before NumPy loads (the environment's count wins: BLAS_THREADS): one for the MLPs (bench.py: replay
# 2.8x faster than with two on 2 cores), two for Atari's CNN (build); an idle one sleeps after 2^4 cycles, not 2^28.
BLAS_THREADS = os.environ.get("OPENBLAS_NUM_THREADS")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_THREAD_TIMEOUT"):
    os.environ.setdefault(_var, "4" if _var == "OPENBLAS_THREAD_TIMEOUT" else "1")

import contextlib
import dataclasses
import math
import signal
import sys
import time
from collections import deque
from typing import Literal

import numpy as np

import cli
import evaluation
import lock
import nets
import runs
from envs import Envs, InputError, is_atari, is_mujoco
from replay import ReplayBuffer, Trajectories


@dataclasses.dataclass
class Config:
    """Every setting of a run, in --help's order; each field is a flag (``total_steps`` -> ``--total-steps``)."""

    nenvs: int = 16
    """Parallel environments, the paper's threads."""
    nsteps: int = 5
    """Steps each thread acts per update: Algorithm 1's t_max."""
    total_steps: int = 1_000_000
    """Environment steps to train for, summed over all threads (rounded up to whole updates)."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 1.0
    """GAE(lambda) for the returns and advantages; 1 is Algorithm 1's n-step returns."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus in the loss."""
    vf_coef: float = 0.5
    """Weight of the value loss (R - V(s))^2."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clipping limit."""
    seed: int = 1
    """Seeds the network, actions, replay; env i: seed + i (CartPole's vector env: seed); resumed: + updates done."""
    buffer: int = 0
    """Replay buffer size: past trajectories kept per thread (Sec. III-B). 0 is the A2C baseline."""
    sample: int = 0
    """Past trajectories replayed per thread and update, besides the latest one (at most --buffer)."""
    prioritized: bool = False
    """Sample past trajectories by softmax(G / temperature), not uniformly; G: the stored R of their first step."""
    temperature: float = 1.0
    """Softmax temperature of prioritised sampling; large values approach uniform sampling."""
    correction: Literal["none", "vtrace", "recompute"] = "none"
    """Targets of replayed data: none (the stored R: our reading of the paper), vtrace (IMPALA), recompute (V now)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of each trunk; for Atari, the dense layers after the convolutions."""
    arch: Literal["shared", "separate"] = "separate"
    """shared: one trunk for policy and value (paper, Sec. II); separate: one trunk each (SB3's default)."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Hidden-layer activation of the MLP trunks; the Atari CNN always uses ReLU, as the Nature DQN."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy (continuous actions)."""
    dtype: Literal["float32", "float64"] = "float32"
    """Floating-point type of the network (float32 is faster; the gradient checks run in float64)."""
    lr: float = 7e-4
    """RMSProp learning rate."""
    lr_schedule: Literal["constant", "linear"] = "constant"
    """constant, or linear decay from --lr toward 0 over --total-steps (as RL Zoo's lin_<lr> schedules)."""
    lr_decay_start: int = 0
    """Env step where the linear decay starts (constant --lr before; past --total-steps: constant)."""
    rms_alpha: float = 0.99
    """RMSProp smoothing constant alpha."""
    rms_eps: float = 1e-5
    """RMSProp epsilon: outside the square root (PyTorch), inside it with --rms-tf-like (TensorFlow)."""
    rms_tf_like: bool = False
    """TensorFlow's RMSProp instead: v starts at 1, eps inside the square root (stabler on Atari)."""
    env: str = "CartPole-v1"
    """Gymnasium environment id (CartPole-v1, MountainCar-v0, InvertedPendulum-v5, Hopper-v5, ...)."""
    preset: Literal["env", "paper", "none"] = "env"
    """Settings under your flags: env (this env's, cli.PRESETS), paper (baselines' A2C, cli.PAPER), none."""
    norm_obs: bool | None = None
    """Normalise observations with running statistics (default: on for MuJoCo envs, off otherwise)."""
    norm_reward: bool = False
    """Scale rewards by the running std of the discounted return."""
    fire_reset: bool = False
    """Atari: press FIRE after a reset and each lost life (baselines' FireResetEnv): Breakout's, BeamRider's presets."""
    workers: bool | None = None
    """Step the envs in worker processes, one per env (AsyncVectorEnv): default on for Atari (bench.py), else off."""
    logdir: str = ""
    """Output directory (default: runs/<env>__b<buffer>_s<sample>[_p][_<correction>]__seed<seed>)."""
    save: str = ""
    """Where to write the model checkpoint (default: <logdir>/model.npz)."""
    load: str = ""
    """Start from this checkpoint's parameters, optimizer state and normalisation statistics."""
    overwrite: bool = False
    """Replace the outputs of an earlier run in --logdir instead of refusing."""
    resume: bool = False
    """Continue the run in --logdir from its last checkpoint (the CLI's --resume DIR)."""
    log_interval: int = 100
    """Updates between rows of progress.csv."""
    save_interval: int = 1000
    """Updates between checkpoints (one is always written at the end)."""
    quiet: bool = False
    """Print nothing while training."""


def preset_config(env: str = Config.env, **overrides) -> Config:
    """A Config for ``env`` with its preset (``overrides["preset"]``, "env" by default) applied, then ``overrides``."""
    return Config(env=env, **{**cli.preset_settings(env, overrides.get("preset", "env")), **overrides})


def resolve(config: Config) -> Config:
    """Fill the settings whose default depends on others (logdir, save path, norm_obs, workers)."""
    tag = f"b{config.buffer}_s{config.sample}{'_p' if config.prioritized else ''}"
    tag += "" if config.correction == "none" else f"_{config.correction}"
    logdir = config.logdir or os.path.join("runs", f"{config.env}__{tag}__seed{config.seed}")
    norm_obs = is_mujoco(config.env) if config.norm_obs is None else config.norm_obs
    workers = is_atari(config.env) if config.workers is None else config.workers
    save = config.save or os.path.join(logdir, "model.npz")
    return dataclasses.replace(config, logdir=logdir, save=save, norm_obs=norm_obs, workers=workers)


# --- Returns and V-trace targets. Shapes (..., T) with values (..., T + 1): V(s_0) ... V(s_T), where T is t_max
# (Algorithm 1's global counter T is ``Run.step``).


def nstep_returns(
    rewards: np.ndarray, values: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
    gamma: float, lam: float = 1.0,
) -> np.ndarray:  # fmt: skip
    """Algorithm 1's returns: R <- V(s_t) (0 at a terminal), then R <- r_i + gamma R for i = t-1 .. t_start.

    Within a trajectory an episode end cuts the recursion: after a terminal R = 0, after a time limit
    R = V(final obs), which under NEXT_STEP autoreset is ``values[..., i + 1]``. With ``lam`` < 1 these
    are the lambda-returns R <- r_i + gamma ((1 - lam) V(s_{i+1}) + lam R), whose advantages R - V are
    GAE(lambda) (Schulman et al. 2016); ``lam`` = 1 is exactly Algorithm 1.
    rewards, terminated, truncated: (..., T); values: (..., T + 1) -> returns (..., T).
    """
    returns = np.empty_like(rewards)
    ret = values[..., -1]  # R <- V(s_t) at the trajectory's end (0 if terminal: the loop's first pass)
    for i in reversed(range(rewards.shape[-1])):  # a loop over the t_max steps, vectorised over threads
        if lam != 1.0:
            ret = lam * ret + (1.0 - lam) * values[..., i + 1]
        ret = np.where(terminated[..., i], 0.0, np.where(truncated[..., i], values[..., i + 1], ret))
        ret = rewards[..., i] + gamma * ret  # Algorithm 1: R <- r_i + gamma R
        returns[..., i] = ret
    return returns


def vtrace(
    rewards: np.ndarray, values: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
    log_ratio: np.ndarray, gamma: float, lam: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """V-trace targets (Espeholt et al. 2018, IMPALA) with rho-bar = c-bar = 1 and c_s = lam min(1, rho_s).

    IMPALA's Eq. (1): v_s = V(x_s) + sum_{t>=s} gamma^(t-s) (prod_{s<=i<t} c_i) delta_t,
             delta_t = rho_t (r_t + gamma V(x_{t+1}) - V(x_t)),
    computed by the recursion of Remark 1: v_s - V(x_s) = delta_s + gamma c_s (v_{s+1} - V(x_{s+1})).
    Its Sec. 4.1 (end): lam < 1 in c_s mixes in the 1-step targets, as ``--gae-lambda`` does on-policy.
    Sec. 4.2: the policy gradient uses rho_s (r_s + gamma v_{s+1} - V(x_s)).
    Episode ends cut the recursion as in ``nstep_returns``. On-policy (log_ratio = 0) v_s equals the
    lambda-return ``nstep_returns(..., lam)``; at lam = 1 the advantage equals R_s - V(x_s) too.

    log_ratio = log pi(a|s) - log mu(a|s): (..., T). -> (v_s (..., T), advantages (..., T), rho (..., T)).
    """
    rho = np.minimum(1.0, np.exp(log_ratio))  # rho_t = min(1, pi/mu); c_t = lam rho_t below
    done = terminated | truncated
    next_values = np.where(terminated, 0.0, values[..., 1:])  # V(x_{t+1}); V(final obs) on truncation
    deltas = rho * (rewards + gamma * next_values - values[..., :-1])
    acc = np.zeros_like(values[..., -1])
    vs_minus_v = np.empty_like(rewards)
    for s in reversed(range(rewards.shape[-1])):
        acc = deltas[..., s] + gamma * (lam * rho[..., s]) * np.where(done[..., s], 0.0, acc)  # Remark 1, c_s
        vs_minus_v[..., s] = acc
    vs = values[..., :-1] + vs_minus_v
    vs_next = np.concatenate([vs[..., 1:], values[..., -1:]], axis=-1)  # v_{s+1}; V(x_T) at the end
    vs_next = np.where(terminated, 0.0, np.where(truncated, values[..., 1:], vs_next))
    return vs, rewards + gamma * vs_next - values[..., :-1], rho


# --- Algorithm 1: acting, the minibatch, the update. ------------------------------------------------


def collect(
    envs: Envs, model: nets.ActorCritic, rng: np.random.Generator, obs: np.ndarray, seg: Trajectories,
    step_count: int,
) -> tuple[np.ndarray, list[tuple[float, int, int, int]], np.ndarray, list[tuple]]:  # fmt: skip
    """Every thread acts for t_max steps ("Perform a_t according to policy pi(a_t|s_t; theta')"), filling ``seg``
    (M = 1) in place but for its returns; ``step_count``: the env steps before. -> (next observations, finished
    episodes as (return, length, thread, total env steps at its end), V(s_0) ... V(s_T) (N, T + 1) for the
    returns, the shared trunk's forward passes for ``ActorCritic.join_passes``)."""
    nsteps, shared = seg.rewards.shape[2], model.arch == "shared"
    episodes, passes = [], []
    values = np.zeros((envs.num_envs, nsteps + 1)) if shared else None  # (N, T + 1): V(s_0) ... V(s_T)
    for t in range(nsteps):
        if shared:  # one pass of the shared trunk gives both heads (the Atari CNN: no second pass over the T steps)
            passes.append((*model.forward(envs.normalize_obs(obs)), model.caches()))  # A2C learns on it (learn)
            head, values[:, t] = passes[-1][:2]
        else:  # the policy trunk alone; the value trunk runs once below, batched over all steps (faster)
            head = model.policy(envs.normalize_obs(obs))
        dist = model.dist(head)
        actions = dist.sample(rng)
        seg.obs[:, 0, t], seg.actions[:, 0, t], seg.logp[:, 0, t] = obs, actions, dist.log_prob(actions)
        result = envs.step(actions)  # "Receive reward r_t and new state s_{t+1}"
        seg.rewards[:, 0, t], seg.terminated[:, 0, t] = result.reward, result.terminated
        seg.truncated[:, 0, t], seg.valid[:, 0, t] = result.truncated, ~result.reset_step
        episodes += [(*e, step_count + (t + 1) * envs.num_envs) for e in result.episodes]
        obs = result.obs
    seg.obs[:, 0, nsteps] = obs
    # R <- V(s_t) at the end, and V(final obs) where a time limit cut an episode (a row of seg.obs).
    if shared:
        values[:, nsteps] = model.value(envs.normalize_obs(obs))
    else:
        all_obs = envs.normalize_obs(seg.obs[:, 0]).reshape(-1, *envs.obs_shape)  # (N (T + 1), *obs_shape)
        values = model.value(all_obs).reshape(-1, nsteps + 1)
    return obs, episodes, values, passes


def minibatch(seg: Trajectories, replay: ReplayBuffer | None, rng: np.random.Generator, config: Config) -> Trajectories:
    """Sec. III-B: the latest trajectory of every thread (always, first) plus k = min(--sample, stored) past ones.

    ``update_once`` adds the latest to the buffer after this draw, so the past ones are distinct from it.
    -> (N, 1 + k, T, ...).
    """
    if replay is None or not replay.size:  # --buffer 0: the A2C baseline, on-policy (or nothing stored yet)
        return seg
    return seg.concat(replay.sample(config.sample, rng, config.prioritized, config.temperature))


def learning_rate(config: Config, update: int, n_updates: int) -> float:
    """--lr for update ``update`` (1-based) of ``n_updates``: constant, or scaled by the fraction left
    of the updates from --lr-decay-start on.

    >>> late = Config(lr=1.0, lr_schedule="linear", nenvs=1, nsteps=1, lr_decay_start=2)
    >>> [learning_rate(late, u, 4) for u in (1, 2, 3, 4)]
    [1.0, 1.0, 1.0, 0.5]
    """
    start = config.lr_decay_start // (config.nenvs * config.nsteps)  # updates before the decay
    if config.lr_schedule == "constant" or update - 1 < start:
        return config.lr
    return config.lr * (1.0 - (update - 1 - start) / (n_updates - start))


def targets(model: nets.ActorCritic, envs: Envs, obs: np.ndarray, batch: Trajectories, config: Config) -> tuple:
    """The loss's targets for ``--correction``: the stored returns (none, the paper's); V-trace targets, advantages
    and importance weights from the current network (vtrace); or ``nstep_returns`` recomputed from the stored rewards
    with the current critic (recompute: a stale bootstrap refreshed, the behaviour policy's actions kept, no weights).
    obs: (N, M, T + 1, *obs_shape) normalised. -> (returns, advantages or None, weights or None), each (N, M, T)."""
    if config.correction == "none":
        return batch.returns, None, None
    ends = (batch.terminated, batch.truncated)  # (N, M, T) each: where the recursions are cut
    if config.correction == "recompute":
        values = model.value(obs.reshape(-1, *envs.obs_shape)).reshape(obs.shape[:3])  # (N, M, T + 1): V now
        return nstep_returns(batch.rewards, values, *ends, config.gamma, config.gae_lambda), None, None
    # vtrace: a forward pass over every row (s_T too); sharing the loss's was 5% faster but rounds rows otherwise.
    n, m, t = batch.rewards.shape
    head, values = model.forward(obs.reshape(-1, *envs.obs_shape))  # (N M (T + 1), A), (N M (T + 1),)
    head = head.reshape(n, m, t + 1, -1)[:, :, :-1].reshape(n * m * t, -1)  # (N M T, A): s_T dropped
    logp = model.dist(head).log_prob(batch.actions.reshape(n * m * t, *batch.actions.shape[3:]))  # (N M T,)
    log_ratio = logp.reshape(n, m, t) - batch.logp  # (N, M, T): log pi - log mu; values: (N, M, T + 1) below
    return vtrace(batch.rewards, values.reshape(n, m, t + 1), *ends, log_ratio, config.gamma, config.gae_lambda)


def learn(model: nets.ActorCritic, opt: nets.RMSProp, envs: Envs, batch: Trajectories, config: Config,
          passes: list | tuple = ()) -> dict:  # fmt: skip
    """The gradients of Algorithm 1 over the minibatch's valid steps (autoreset steps left out; none at all: no
    update, NaN statistics), with the targets of ``targets``, and one RMSProp step with clipping. A shared trunk's
    A2C batch (the latest trajectory alone) takes collect's ``passes`` as the loss's forward pass (the same numbers:
    same parameters, same states), unless an autoreset step was left out: then a fresh pass, as the recorded runs did.
    """
    obs, valid = envs.normalize_obs(batch.obs), batch.valid  # (N, M, T + 1, *obs_shape), (N, M, T)
    if not valid.any():  # --nsteps 1, every thread on an autoreset step: nothing to learn from, no update
        return dict.fromkeys([*(f.name for f in dataclasses.fields(nets.LossInfo)), "grad_norm"], math.nan)
    returns, advantages, weights = targets(model, envs, obs, batch, config)  # (N, M, T), or None
    reused = model.join_passes(passes) if passes and valid.shape[1] == 1 and valid.all() else None  # (B, A), (B,)
    info = nets.a2c_loss(
        model, obs[:, :, :-1][valid], batch.actions[valid], returns[valid], outputs=reused,  # (B, ...): B valid steps
        advantages=None if advantages is None else advantages[valid],
        weights=None if weights is None else weights[valid], vf_coef=config.vf_coef, ent_coef=config.ent_coef,
    )  # fmt: skip
    flat_grads = {"all": model.flat_grads}  # every gradient, as one vector (ActorCritic.pack)
    grad_norm = nets.clip_grad_norm(flat_grads, config.max_grad_norm)
    if not (math.isfinite(info.loss) and math.isfinite(grad_norm)):
        raise FloatingPointError(f"non-finite loss {info.loss} or gradient norm {grad_norm}")
    opt.step(flat_grads)
    return {**vars(info), "grad_norm": grad_norm}  # vars: asdict's deep copy took 3% of an update


def build(config: Config, rng: np.random.Generator, training: bool = True) -> tuple[Envs, nets.ActorCritic]:
    """The vector env and the network for ``config``, and its BLAS threads (``runs.training_blas_threads``)."""
    runs.use_blas_threads(runs.training_blas_threads(config, BLAS_THREADS))  # Atari's CNN: two; a resume: as before
    workers = training and bool(config.workers)  # evaluation and recording step in this process
    envs = Envs(
        config.env, config.nenvs, config.seed, norm_obs=config.norm_obs, norm_reward=config.norm_reward,
        gamma=config.gamma, workers=workers, fire_reset=config.fire_reset,
    )  # fmt: skip
    envs.training = training
    model = nets.ActorCritic(
        envs.obs_shape if envs.images else envs.obs_shape[0], envs.action_kind, envs.action_dim, rng,
        config.hidden, config.arch, config.activation, log_std_init=config.log_std_init, dtype=np.dtype(config.dtype),
    )  # fmt: skip
    return envs, model


def make_optimizer(model: nets.ActorCritic, config: Config) -> nets.RMSProp:
    """RMSProp over the model's one flat parameter vector (ActorCritic.pack)."""
    return nets.RMSProp({"all": model.flat_params}, config.lr, config.rms_alpha, config.rms_eps, config.rms_tf_like)


# --- The loop around Algorithm 1, and the command line. ---------------------------------------------

# Where update_once spends its time: acting includes the returns, replay sampling the buffer's add.
PHASES = ("acting", "env stepping", "replay sampling", "learning")


@dataclasses.dataclass
class Run:
    """What Algorithm 1's loop carries from one update to the next (made by ``start_run``)."""

    config: Config
    rng: np.random.Generator  # the one generator: network init, actions, replay sampling
    envs: Envs
    model: nets.ActorCritic
    opt: nets.RMSProp
    seg: Trajectories  # (N, 1, T, ...) the latest trajectory of every thread
    replay: ReplayBuffer | None  # None for the A2C baseline (--buffer 0)
    n_updates: int
    obs: np.ndarray | None = None  # (N, *obs_shape) raw observations the threads act on next
    step: int = 0  # env steps so far, over all threads
    update: int = 0
    seconds: dict[str, float] = dataclasses.field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    started: float = dataclasses.field(default_factory=time.time)  # when this process began the run (or its resume)
    earlier_seconds: float = 0.0  # a resumed run's earlier parts, to their last checkpoint (NaN: not recorded)


def start_run(config: Config) -> Run:
    """The envs, network, optimizer and replay buffer for a resolved ``config``; restored from its --load or
    --resume checkpoint (a resumed run goes on with the stored RNG, counters, replay buffer and wall seconds)."""
    runs.keep_freed_memory()  # Atari's large temporaries reused, not zeroed by the kernel at every update
    rng = np.random.default_rng(config.seed)
    envs, model = build(config, rng)
    n, t = config.nenvs, config.nsteps
    replay = ReplayBuffer(config.buffer, n, t, envs) if config.buffer > 0 else None
    opt, seg = make_optimizer(model, config), Trajectories.zeros(n, 1, t, envs)
    run = Run(config, rng, envs, model, opt, seg, replay, n_updates=math.ceil(config.total_steps / (n * t)))
    try:
        if config.load or config.resume:
            path = config.save if config.resume else config.load
            extra = runs.load_checkpoint(path, model, run.opt, envs, config, rng)  # a resume: rng restored too
            if config.resume:  # go on exactly where the checkpoint stopped, but for the env states
                run.step, run.update = (int(x) for x in extra["counters"])
                run.earlier_seconds = float(extra["seconds"]) if "seconds" in extra else math.nan
                if replay is not None:
                    replay.load_state_dict(extra)
        envs.seed = config.seed + run.update  # a resumed run starts fresh episodes, not the first ones again
        run.obs = envs.reset()
    except BaseException:  # an unfit checkpoint: no env (or env worker process) is left behind
        envs.close()
        raise
    return run


def update_once(run: Run) -> tuple[list[tuple[float, int, int, int]], dict]:
    """One pass of Algorithm 1's outer loop over all threads; adds its time per phase to ``run.seconds``.

    -> (the episodes that ended, as ``collect`` gives them; the loss statistics of ``learn``).
    """
    config, clock, seg = run.config, run.seconds, run.seg  # seg: the latest trajectory of every thread (N, 1, T, ...)
    run.update += 1
    # Algorithm 1: "Reset gradient", "Synchronize thread-specific parameters": one shared network, gradients afresh
    t0, env_before = time.perf_counter(), run.envs.step_seconds
    run.obs, episodes, values, passes = collect(run.envs, run.model, run.rng, run.obs, seg, run.step)
    run.step += config.nenvs * config.nsteps
    # Algorithm 1: R <- V(s_t) (0 at a terminal), then R <- r_i + gamma R for i = t - 1 down to t_start
    seg.returns[:, 0] = nstep_returns(
        seg.rewards[:, 0], values, seg.terminated[:, 0], seg.truncated[:, 0], config.gamma, config.gae_lambda
    )
    t1 = time.perf_counter()
    batch = minibatch(seg, run.replay, run.rng, config)
    if run.replay is not None:
        run.replay.add(seg)  # Algorithm 1: "Add the trajectory into replay buffer" (after the draw: distinct)
    t2 = time.perf_counter()
    run.opt.lr = learning_rate(config, run.update, run.n_updates)
    stats = learn(run.model, run.opt, run.envs, batch, config, passes)  # "Replay the mini-batch and update the network"
    run.envs.update_obs_stats(seg.obs[:, 0, :-1])  # (N, T, *obs_shape); after learn, which normalised as acting
    t3 = time.perf_counter()
    env_seconds = run.envs.step_seconds - env_before
    for phase, seconds in zip(PHASES, (t1 - t0 - env_seconds, env_seconds, t2 - t1, t3 - t2), strict=True):
        clock[phase] += seconds
    return episodes, stats


def train(config: Config) -> dict:
    """Run Algorithm 1 for ``config.total_steps`` steps; write the run outputs; return a summary dict.

    SIGINT, SIGTERM and SIGHUP end the run after the current update with a checkpoint (``summary["signal"]``).
    A non-finite loss or gradient raises FloatingPointError; the last checkpoint written stays valid.
    """
    config = resolve(config)
    cli.validate(config)
    with contextlib.ExitStack() as cleanup:  # undone in reverse order, however the run ends
        cleanup.enter_context(lock.claim(config))  # the folder: locked, writable, no earlier run (or InputError)
        run = start_run(config)  # envs and checkpoint: the last checks that can fail, before anything is written
        cleanup.callback(run.envs.close)
        if config.resume and (done := runs.check_resume(config, run.step, run.n_updates, run.update)):
            return runs.already_finished(config, done)
        runs.remove_outputs(config)  # with --overwrite, the earlier run's (every check has passed)
        preset = {k: v for k, v in cli.preset_settings(config.env, config.preset).items() if getattr(config, k) == v}
        log = runs.RunLog(config, preset, resume_step=run.step if config.resume else None)
        cleanup.callback(log.close)
        progress = cli.ProgressLine(run.n_updates * config.nenvs * config.nsteps, config.quiet, run.step)
        cleanup.callback(progress.done)
        cli.print_start(config, cli.as_flags(preset), run.replay, run.step)  # unless --quiet
        recent: deque = deque(log.kept_returns[-100:], maxlen=100)  # Sec. III-C's running average (window 100: ours)
        stop = cli.catch_stop_signals(cleanup)  # SIGINT, SIGTERM, SIGHUP: stop after this update, checkpointed
        while run.update < run.n_updates and stop["signal"] is None:  # Algorithm 1: for T < T_max
            try:
                episodes, stats = update_once(run)
            except FloatingPointError as e:
                where = f"training diverged at update {run.update} (step {run.step:,})"
                raise FloatingPointError(f"{where}: {e}; {runs.last_checkpoint(config.save)}") from None
            log.episodes(episodes)
            recent.extend(e[0] for e in episodes)  # e: (return, length, thread, step at its end)
            last = run.update == run.n_updates
            if run.update % config.log_interval == 0 or last:
                log.row(runs.progress_row(run.step, run.update, progress, recent, stats))
            if run.update % config.save_interval == 0:
                runs.save_checkpoint(run)
            progress.show(run.step, recent, force=last)
        runs.save_checkpoint(run)
        return runs.finish(config, run, log.episode_count, recent, progress, stop["signal"])  # lock, handlers held


def load_policy(path: str, nenvs: int, seed: int, env: str | None = None) -> tuple[Config, Envs, nets.ActorCritic]:
    """The network and frozen env statistics of a checkpoint, with ``nenvs`` fresh envs seeded ``seed``."""
    stored = runs.read_checkpoint_config(path, env)
    config = cli.config_from_dict(Config, stored, nenvs=nenvs, seed=seed)
    envs, model = build(config, np.random.default_rng(seed), training=False)
    runs.load_checkpoint(path, model, None, envs)
    return config, envs, model


def main(argv: list[str] | None = None) -> int:
    """The command line: train (or resume) a run, or evaluate a saved one. -> the exit code."""
    try:
        args, resume_dir, episodes, gif = cli.parse(Config, argv)
        if resume_dir is not None:
            stored = runs.stored_settings(resume_dir, args)  # the run in DIR, wherever it was started
            config = cli.config_from_dict(Config, stored, **{**args, "resume": True, "overwrite": False, "load": ""})
        else:
            config = preset_config(**args)
        if episodes is not None:
            cli.validate(config)  # the flags given with --eval (--seed, --nenvs ...)
            path, env = config.load or resolve(config).save, args.get("env")
            evaluation.report(path, episodes, gif, lambda n: load_policy(path, n, config.seed, env))
            return 0
        summary = train(config)
    except InputError as e:
        print(f"a2cer.py: error: {e}", file=sys.stderr)
        return 2
    except (FloatingPointError, OSError, MemoryError) as e:  # divergence, a full disk, too many --nenvs for the RAM
        print(f"a2cer.py: {e or type(e).__name__}", file=sys.stderr)  # the first two name the last good checkpoint
        return 1
    except KeyboardInterrupt as e:  # Ctrl-C or a kill outside the training loop (whose handler checkpoints), --eval's
        return cli.interrupted("a2cer.py", e)  # one line; 130, or 143 after SIGTERM (cli.terminate)
    return 128 + signal.Signals[summary["signal"]].value if summary["signal"] else 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, cli.terminate)  # a kill before or after the training loop: ended as a Ctrl-C
    sys.exit(main())
