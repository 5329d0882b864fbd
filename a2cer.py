"""A2CER: advantage actor-critic with experience replay (the paper's Algorithm 1), in plain NumPy.

    python a2cer.py --env CartPole-v1 --buffer 10 --sample 5     # A2C with replay (Sec. III-B)
    python a2cer.py --env CartPole-v1 --buffer 0                 # the A2C baseline (Sec. IV-A)

The N "threads" of Algorithm 1 are the N members of a synchronous vector env (``envs.py``); they share
one network (``nets.py``), so "synchronize thread-specific parameters" is implicit. Each update:

1. every thread acts for ``t_max`` (``--nsteps``) steps                       -> ``collect``
2. R <- V(s_t) (0 at a terminal), R <- r_i + gamma R backwards               -> ``nstep_returns``
3. "Add the trajectory into replay buffer"; the latest trajectory plus
   ``--sample`` past ones per thread form the minibatch (Sec. III-B)          -> ``ReplayBuffer``
4. the policy and value gradients of Algorithm 1 over the whole minibatch,
   one RMSProp step ("Replay the mini-batch and update the network")         -> ``learn``

Importable as well as runnable:

    >>> from a2cer import Config, preset_config, train
    >>> config = preset_config("CartPole-v1", total_steps=2000, quiet=True, logdir="/tmp/a2cer-doc")
    >>> summary = train(config)  # doctest: +SKIP
"""

from __future__ import annotations

import os

# The networks are small: BLAS threads cost more in synchronisation than they bring (bench.py measured
# replay training about 2.8x faster with one thread on 2 cores). This must run before NumPy loads its
# BLAS; a value set in the environment wins.
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in BLAS_THREAD_VARS:
    os.environ.setdefault(_var, "1")

import argparse
import ast
import contextlib
import dataclasses
import inspect
import json
import math
import signal
import subprocess
import sys
import time
import typing
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

import nets
from envs import Envs, InputError, atari_wrappers, check_env_id, is_atari, is_mujoco


@dataclass
class Config:
    """Every setting of a run; each field is a command-line flag (``total_steps`` -> ``--total-steps``)."""

    env: str = "CartPole-v1"
    """Gymnasium environment id (CartPole-v1, MountainCar-v0, InvertedPendulum-v5, Hopper-v5, ...)."""
    buffer: int = 0
    """Replay buffer size: past trajectories kept per thread (Sec. III-B). 0 is the A2C baseline."""
    sample: int = 0
    """Past trajectories replayed per thread and update, besides the latest one (at most --buffer)."""
    prioritized: bool = False
    """Sample past trajectories with probability softmax(return / temperature) instead of uniformly."""
    temperature: float = 1.0
    """Softmax temperature of prioritised sampling; large values approach uniform sampling."""
    correction: Literal["none", "vtrace"] = "none"
    """Off-policy correction of replayed data: none (the paper) or vtrace (IMPALA, rho-bar = c-bar = 1)."""
    nenvs: int = 16
    """Parallel environments, the paper's threads."""
    nsteps: int = 5
    """Steps each thread acts per update: Algorithm 1's t_max."""
    total_steps: int = 1_000_000
    """Environment steps to train for, summed over all threads."""
    seed: int = 1
    """Seed of the network, the action sampling, replay sampling and the environments (member i: seed + i)."""
    lr: float = 7e-4
    """RMSProp learning rate."""
    lr_schedule: Literal["constant", "linear"] = "constant"
    """constant, or linear decay from --lr to 0 over --total-steps (as Stable-Baselines3's lin_ schedules)."""
    lr_decay_start: int = 0
    """Env step where the linear schedule starts to decay (constant --lr before it); 0: from the start.
    At or past --total-steps the lr stays constant, until a --resume with more --total-steps reaches it."""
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
    rms_alpha: float = 0.99
    """RMSProp smoothing constant alpha."""
    rms_eps: float = 1e-5
    """RMSProp epsilon: outside the square root (PyTorch), inside it with --rms-tf-like (TensorFlow)."""
    rms_tf_like: bool = False
    """TensorFlow's RMSProp instead: v starts at 1, eps inside the square root (stabler on Atari)."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy (continuous actions)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of each trunk; for Atari, the dense layers after the convolutions."""
    arch: Literal["shared", "separate"] = "separate"
    """shared: one trunk for policy and value (paper, Sec. II); separate: one trunk each (SB3's default)."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Hidden-layer activation of the MLP trunks; the Atari CNN always uses ReLU, as the Nature DQN."""
    dtype: Literal["float32", "float64"] = "float32"
    """Floating-point type of the network (float32 is faster; the gradient checks run in float64)."""
    norm_obs: bool | None = None
    """Normalise observations with running statistics (default: on for MuJoCo envs, off otherwise)."""
    norm_reward: bool = False
    """Scale rewards by the running std of the discounted return."""
    fire_reset: bool = False
    """Atari: press FIRE after a reset and after every lost life (OpenAI baselines' FireResetEnv);
    Breakout's ball waits for it. On in the Breakout and BeamRider presets; Pong serves by itself."""
    workers: bool | None = None
    """Step the envs in worker processes, one per env, beside the learner (Gymnasium's AsyncVectorEnv);
    default: on for Atari, whose emulator is slow enough to pay for it (bench.py), off otherwise."""
    logdir: str = ""
    """Output directory (default: runs/<env>__b<buffer>_s<sample>[_p]__seed<seed>)."""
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


# Tianshou's MuJoCo A2C benchmark settings (16 envs x 5 steps, RMSProp lr 7e-4 decayed linearly,
# GAE 0.95, return normalisation, log-std initialised to -0.5), with the entropy bonus off: in our
# Hopper tuning runs (1M steps, seed 1) entropy 0.01 ended at a running mean of 883, entropy 0 at 999.
MUJOCO_A2C = {
    "gae_lambda": 0.95,
    "lr_schedule": "linear",
    "norm_obs": True,
    "norm_reward": True,
    "log_std_init": -0.5,
    "ent_coef": 0.0,
}

# OpenAI baselines' Atari A2C (Sec. IV-A's baseline): the Nature CNN shared by policy and value,
# dense 512, TensorFlow's RMSProp, and the baselines defaults otherwise (16 envs x 5 steps, lr 7e-4,
# entropy 0.01). With PyTorch's RMSProp the first updates collapsed the policy's entropy to 0.
ATARI_A2C = {"arch": "shared", "hidden": (512,), "rms_tf_like": True}

# Per-environment presets: applied by ``preset_config`` and the CLI, any explicit flag overrides them.
PRESETS: dict[str, dict] = {
    # RL Baselines3 Zoo a2c.yml (CartPole-v1: n_envs 8, ent_coef 0.0).
    "CartPole-v1": {"nenvs": 8, "ent_coef": 0.0},
    # RL Baselines3 Zoo a2c.yml (MountainCar-v0: n_envs 16, ent_coef 0.0, normalize: VecNormalize's
    # observation and reward normalisation). With observations only, our median was -129.6 at 1M.
    "MountainCar-v0": {"nenvs": 16, "ent_coef": 0.0, "norm_obs": True, "norm_reward": True},
    # Our tuning runs (README, "Results"; 3 seeds each of lr 1e-3, 2e-3 and 3e-3 with 8 envs): 8 envs,
    # lr 3e-3 decayed linearly, no entropy bonus, observation normalisation (on for MuJoCo anyway).
    "InvertedPendulum-v5": {"nenvs": 8, "lr": 3e-3, "lr_schedule": "linear", "ent_coef": 0.0, "norm_obs": True},
    # Hopper: log-std 0 and lr 1e-3. Our runs, seeds 1-3 at 1M: the settings above stood still on two
    # seeds (998, 999: 1000 steps of the alive bonus); log-std 0 hopped on all three but fell often (median
    # 975); entropy 0.01 (Tianshou's) 883 and 898; 4 envs 985; log-std 0 with lr 1e-3 median 1258.
    "Hopper-v5": {**MUJOCO_A2C, "log_std_init": 0.0, "lr": 1e-3},
    # HalfCheetah: 4 envs, four times the updates per env step (the Zoo's A2C, 3041, uses 1 env). Our
    # runs, seeds 1-3 at 1M: median 1530 with 4 envs, 1327 with 16.
    "HalfCheetah-v5": {**MUJOCO_A2C, "nenvs": 4},
    "Humanoid-v5": MUJOCO_A2C,
    # Atari: Breakout and BeamRider press FIRE after resets and lost lives, as baselines does (it also
    # does for Pong, which serves by itself; the README's Pong run was made without).
    "PongNoFrameskip-v4": ATARI_A2C,
    "BreakoutNoFrameskip-v4": {**ATARI_A2C, "fire_reset": True},
    "BeamRiderNoFrameskip-v4": {**ATARI_A2C, "fire_reset": True},
}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each dataclass field, read from the class source (the CLI help text)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = nxt.value.value
    return docs


def preset_config(env: str, **overrides) -> Config:
    """A Config for ``env`` with its preset (PRESETS) applied, then ``overrides``."""
    return Config(env=env, **{**PRESETS.get(env, {}), **overrides})


def resolve(config: Config) -> Config:
    """Fill the settings whose default depends on others (logdir, save path, norm_obs, workers)."""
    tag = f"b{config.buffer}_s{config.sample}{'_p' if config.prioritized else ''}"
    logdir = config.logdir or os.path.join("runs", f"{config.env}__{tag}__seed{config.seed}")
    norm_obs = is_mujoco(config.env) if config.norm_obs is None else config.norm_obs
    workers = is_atari(config.env) if config.workers is None else config.workers
    save = config.save or os.path.join(logdir, "model.npz")
    return dataclasses.replace(config, logdir=logdir, save=save, norm_obs=norm_obs, workers=workers)


def validate(config: Config) -> None:
    """Raise InputError, saying what to change, for any setting out of range or contradicting another."""
    check_env_id(config.env)
    positive = ("nenvs", "nsteps", "total_steps", "lr", "temperature", "max_grad_norm", "rms_eps")
    positive += ("log_interval", "save_interval")
    for name in positive:
        if not getattr(config, name) > 0:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got {getattr(config, name)}")
    for name in ("buffer", "sample", "ent_coef", "vf_coef", "lr_decay_start"):
        if getattr(config, name) < 0:
            raise InputError(f"--{name.replace('_', '-')} must be 0 or more, got {getattr(config, name)}")
    if not 0 <= config.gae_lambda <= 1:
        raise InputError(f"--gae-lambda must be in [0, 1], got {config.gae_lambda}")
    if not 0 < config.gamma <= 1:
        raise InputError(f"--gamma must be in (0, 1], got {config.gamma}")
    if not 0 <= config.rms_alpha < 1:
        raise InputError(f"--rms-alpha must be in [0, 1), got {config.rms_alpha}")
    if not config.hidden or min(config.hidden) < 1:
        raise InputError(f"--hidden needs one or more positive sizes, got {config.hidden}")
    if config.lr_decay_start > 0 and config.lr_schedule != "linear":
        raise InputError(f"--lr-decay-start {config.lr_decay_start} has nothing to start: add --lr-schedule linear")
    if config.sample > config.buffer:
        raise InputError(
            f"--sample {config.sample} is larger than --buffer {config.buffer}: "
            "a thread cannot replay more past trajectories than it keeps"
        )
    if config.buffer > 0 and config.sample == 0:
        raise InputError(f"--buffer {config.buffer} with --sample 0 replays nothing: give --sample 1 or more")
    if config.buffer == 0 and (config.prioritized or config.correction != "none"):
        raise InputError("--prioritized and --correction need replay: give --buffer and --sample")
    if config.resume and (config.overwrite or config.load):
        raise InputError("--resume continues a run: it cannot be combined with --overwrite or --load")
    if config.correction not in ("none", "vtrace"):
        raise InputError(f"--correction must be none or vtrace, got {config.correction!r}")


# ----------------------------------------------------------------------------------------------
# Trajectories (Sec. III-B: "each tuple in the replay buffer is a single trajectory").


@dataclass
class Trajectories:
    """M trajectories of T = t_max steps for each of N threads; every array is (N, M, T, ...).

    A trajectory is one pass of Algorithm 1's inner loop for one thread; it may cross an episode end
    (the done flags say where). ``obs`` is raw (normalised at use) and has T + 1 rows, the last being
    the bootstrap observation s_t.
    """

    obs: np.ndarray  # (N, M, T + 1, *obs_shape) raw observations (uint8 images, float64 vectors)
    actions: np.ndarray  # (N, M, T) ints, or (N, M, T, action_dim) unclipped Gaussian samples
    rewards: np.ndarray  # (N, M, T) training rewards (scaled if --norm-reward)
    terminated: np.ndarray  # (N, M, T) bool
    truncated: np.ndarray  # (N, M, T) bool
    valid: np.ndarray  # (N, M, T) bool: False on the NEXT_STEP autoreset steps (never trained on)
    logp: np.ndarray  # (N, M, T) log mu(a|s) of the behaviour policy that acted
    returns: np.ndarray  # (N, M, T) R computed when the trajectory was collected

    @classmethod
    def zeros(cls, n: int, m: int, t: int, envs: Envs) -> Trajectories:
        """Zeroed storage for the observations and actions of ``envs``."""
        continuous = envs.action_kind == "continuous"
        action_shape, action_dtype = ((envs.action_dim,), np.float64) if continuous else ((), np.int64)
        return cls(
            obs=np.zeros((n, m, t + 1, *envs.obs_shape), dtype=envs.obs_dtype),
            actions=np.zeros((n, m, t, *action_shape), dtype=action_dtype),
            rewards=np.zeros((n, m, t)),
            terminated=np.zeros((n, m, t), dtype=bool),
            truncated=np.zeros((n, m, t), dtype=bool),
            valid=np.zeros((n, m, t), dtype=bool),
            logp=np.zeros((n, m, t)),
            returns=np.zeros((n, m, t)),
        )

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def take(self, idx: np.ndarray) -> Trajectories:
        """Per-thread selection: idx (N, k) indices into M -> Trajectories with M = k."""
        rows = np.arange(idx.shape[0])[:, None]
        return Trajectories(**{k: v[rows, idx] for k, v in self.arrays().items()})

    def concat(self, other: Trajectories) -> Trajectories:
        return Trajectories(**{k: np.concatenate([v, getattr(other, k)], axis=1) for k, v in self.arrays().items()})

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in self.arrays().values())


class ReplayBuffer:
    """Sec. III-B: "for each thread, a replay buffer is created" holding its last ``capacity`` trajectories.

    Storage is one preallocated ring of shape (N, capacity, T, ...): slot ``pos`` is overwritten next,
    so the oldest trajectory is dropped first. Thread i samples only from row i. ``sample`` draws k
    distinct past trajectories per thread, uniformly or with the softmax priority of Sec. IV-B:

        p_j = exp((G_j - max G) / T) / sum_l exp((G_l - max G) / T),   G_j = R at the trajectory's first step.

    Drawing without replacement uses the Gumbel-top-k trick: the k largest of log p_j + Gumbel noise
    are a sample of k distinct items drawn one after another with probabilities p (renormalised after
    each draw); with uniform keys it is a uniformly random subset.
    """

    def __init__(self, capacity: int, n: int, t: int, envs: Envs):
        self.capacity = capacity
        self.data = Trajectories.zeros(n, capacity, t, envs)
        self.pos = 0
        self.size = 0

    def add(self, traj: Trajectories) -> None:
        """Store the latest trajectory of every thread (traj has M = 1)."""
        for k, v in self.data.arrays().items():
            v[:, self.pos] = getattr(traj, k)[:, 0]
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The stored trajectories and the ring position, for the checkpoint."""
        arrays = {f"replay/{k}": v for k, v in self.data.arrays().items()}
        return {**arrays, "replay/pos_size": np.array([self.pos, self.size])}

    def load_state_dict(self, arrays: dict[str, np.ndarray]) -> None:
        for k, v in self.data.arrays().items():
            stored = arrays.get(f"replay/{k}")
            if stored is None or stored.shape != v.shape:
                raise InputError(f"the checkpoint's replay buffer does not fit this run ({k})")
            v[...] = stored
        self.pos, self.size = (int(x) for x in arrays["replay/pos_size"])

    def sample(self, k: int, rng: np.random.Generator, prioritized: bool, temperature: float) -> Trajectories:
        """k distinct stored trajectories per thread (all of them while fewer are stored). -> M = min(k, size)."""
        n = self.data.obs.shape[0]
        k = min(k, self.size)
        if prioritized:
            g = self.data.returns[:, : self.size, 0]  # (N, size): G_j
            keys = (g - g.max(axis=1, keepdims=True)) / temperature + rng.gumbel(size=g.shape)
        else:
            keys = rng.random((n, self.size))
        idx = np.argsort(-keys, axis=1, kind="stable")[:, :k]  # (N, k) top-k keys
        return self.data.take(idx)


# ----------------------------------------------------------------------------------------------
# Returns and V-trace targets. Shapes (..., T) with values (..., T + 1): V(s_0) ... V(s_T).


def nstep_returns(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float,
    lam: float = 1.0,
) -> np.ndarray:
    """Algorithm 1's returns: R <- V(s_t) (0 at a terminal), then R <- r_i + gamma R for i = t-1 .. t_start.

    Within a segment an episode end cuts the recursion: after a terminal R = 0, after a time limit
    R = V(final obs), which under NEXT_STEP autoreset is ``values[..., i + 1]``. With ``lam`` < 1 these
    are the lambda-returns R <- r_i + gamma ((1 - lam) V(s_{i+1}) + lam R), whose advantages R - V are
    GAE(lambda) (Schulman et al. 2016); ``lam`` = 1 is exactly Algorithm 1.
    rewards, terminated, truncated: (..., T); values: (..., T + 1) -> returns (..., T).
    """
    returns = np.empty_like(rewards)
    ret = values[..., -1]  # R <- V(s_t) at the segment end
    for i in reversed(range(rewards.shape[-1])):  # a loop over the t_max steps, vectorised over threads
        if lam != 1.0:
            ret = lam * ret + (1.0 - lam) * values[..., i + 1]
        ret = np.where(terminated[..., i], 0.0, np.where(truncated[..., i], values[..., i + 1], ret))
        ret = rewards[..., i] + gamma * ret  # Algorithm 1: R <- r_i + gamma R
        returns[..., i] = ret
    return returns


def vtrace(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    log_ratio: np.ndarray,
    gamma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """V-trace targets (Espeholt et al. 2018, IMPALA) with rho-bar = c-bar = 1.

    Eq. (1): v_s = V(x_s) + sum_{t>=s} gamma^(t-s) (prod_{s<=i<t} c_i) delta_t,
             delta_t = rho_t (r_t + gamma V(x_{t+1}) - V(x_t)),
    computed by the recursion of Remark 1: v_s - V(x_s) = delta_s + gamma c_s (v_{s+1} - V(x_{s+1})).
    Sec. 4.2: the policy gradient uses rho_s (r_s + gamma v_{s+1} - V(x_s)).
    Episode ends cut the recursion as in ``nstep_returns``. On-policy (log_ratio = 0) v_s equals the
    n-step return R_s and the advantage equals R_s - V(x_s).

    log_ratio = log pi(a|s) - log mu(a|s): (..., T). -> (v_s (..., T), advantages (..., T), rho (..., T)).
    """
    rho = np.minimum(1.0, np.exp(log_ratio))  # rho_t = c_t = min(1, pi/mu)
    done = terminated | truncated
    next_values = np.where(terminated, 0.0, values[..., 1:])  # V(x_{t+1}); V(final obs) on truncation
    deltas = rho * (rewards + gamma * next_values - values[..., :-1])
    acc = np.zeros_like(values[..., -1])
    vs_minus_v = np.empty_like(rewards)
    for s in reversed(range(rewards.shape[-1])):
        acc = deltas[..., s] + gamma * rho[..., s] * np.where(done[..., s], 0.0, acc)  # Remark 1
        vs_minus_v[..., s] = acc
    vs = values[..., :-1] + vs_minus_v
    vs_next = np.concatenate([vs[..., 1:], values[..., -1:]], axis=-1)  # v_{s+1}; V(x_T) at the end
    vs_next = np.where(terminated, 0.0, np.where(truncated, values[..., 1:], vs_next))
    return vs, rewards + gamma * vs_next - values[..., :-1], rho


# ----------------------------------------------------------------------------------------------
# Run outputs: monitor.csv (one row per episode), progress.csv (one row per log interval), config.json.

PROGRESS_FIELDS = (
    "step updates fps return_mean return_median return_min return_max "
    "policy_loss value_loss entropy grad_norm explained_variance"
).split()


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_info() -> dict:
    """Package versions, the BLAS thread count and the git commit, recorded in config.json.

    The thread count is part of the result: the same seed and flags repeat bit for bit with the same
    ``OPENBLAS_NUM_THREADS``, but a different count rounds the matrix products differently.
    """
    import importlib.metadata

    import gymnasium

    info = {"python": sys.version.split()[0], "numpy": np.__version__, "gymnasium": gymnasium.__version__}
    for package in ("mujoco", "ale-py"):
        try:
            info[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            info[package] = None
    info["blas_threads"] = {var: os.environ.get(var) for var in BLAS_THREAD_VARS}
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        info["git_commit"] = commit.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


class RunLog:
    """The files of one run in ``logdir``, flushed as they are written.

    On resume the rows written after the checkpoint's step are dropped (the run repeats those steps),
    and new rows are appended, so the files have no duplicated or missing rows.
    """

    def __init__(self, config: Config, preset: dict, resume_step: int | None = None):
        os.makedirs(config.logdir, exist_ok=True)
        doc = {"config": dataclasses.asdict(config), "preset": preset, **run_info()}
        write_atomic(os.path.join(config.logdir, "config.json"), json.dumps(doc, indent=2) + "\n")
        monitor_path = os.path.join(config.logdir, "monitor.csv")
        progress_path = os.path.join(config.logdir, "progress.csv")
        self.kept_returns: list[float] = []
        if resume_step is None:
            self.t_start = time.time()
            header = "#" + json.dumps({"t_start": self.t_start, "env_id": config.env}) + "\nr,l,t,thread,step\n"
            write_atomic(monitor_path, header)
            write_atomic(progress_path, ",".join(PROGRESS_FIELDS) + "\n")
        else:
            monitor = keep_rows_until(monitor_path, 2, "step", resume_step)
            keep_rows_until(progress_path, 1, "step", resume_step)
            self.t_start = json.loads(monitor[0][1:])["t_start"]
            self.kept_returns = [float(line.split(",")[0]) for line in monitor[2:]]
        self.monitor = open(monitor_path, "a")
        self.progress = open(progress_path, "a")

    def episodes(self, episodes: list[tuple[float, int, int, int]]) -> None:
        for ret, length, thread, step in episodes:
            self.monitor.write(f"{ret:.6g},{length},{time.time() - self.t_start:.3f},{thread},{step}\n")
        if episodes:
            self.monitor.flush()

    def row(self, row: dict) -> None:
        """One progress.csv row: the counters (step, updates) in full, the statistics to 6 digits."""
        cells = (str(v) if isinstance(v, int) else f"{v:.6g}" for v in (row[k] for k in PROGRESS_FIELDS))
        self.progress.write(",".join(cells) + "\n")
        self.progress.flush()

    def close(self) -> None:
        self.monitor.close()
        self.progress.close()


def keep_rows_until(path: str, header_lines: int, column: str, last_step: int) -> list[str]:
    """Rewrite the CSV at ``path`` (atomically) without its rows whose ``column`` is above ``last_step``."""
    try:
        with open(path) as f:
            lines = f.read().splitlines()
        col = lines[header_lines - 1].split(",").index(column)
        # float(): progress.csv files of earlier versions wrote steps of a million and more as 1.2e+06
        kept = lines[:header_lines] + [x for x in lines[header_lines:] if int(float(x.split(",")[col])) <= last_step]
    except (OSError, ValueError, IndexError) as e:
        raise InputError(f"cannot resume: {path} is missing or malformed ({type(e).__name__}: {e})") from None
    write_atomic(path, "\n".join(kept) + "\n")
    return kept


class ProgressLine:
    """One status line: redrawn in place on a terminal (every 0.5 s), a plain line every 10 s otherwise."""

    def __init__(self, total_steps: int, quiet: bool, start_step: int = 0):
        self.total, self.quiet, self.start_step = total_steps, quiet, start_step
        self.tty = sys.stdout.isatty()
        self.t0 = self.last = time.time()

    def steps_per_second(self, step: int) -> float:
        return (step - self.start_step) / max(time.time() - self.t0, 1e-9)

    def show(self, step: int, recent: deque, force: bool = False) -> None:
        now = time.time()
        if self.quiet or not (force or now - self.last >= (0.5 if self.tty else 10.0)):
            return
        self.last = now
        sps = self.steps_per_second(step)
        mean = f"{np.mean(recent):8.2f}" if recent else "     n/a"
        eta = (self.total - step) / max(sps, 1e-9)
        line = f"step {step:>10,}/{self.total:,}  {sps:7.0f} steps/s  return(100) {mean}  ETA {eta:6.0f}s"
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", flush=True)

    def done(self) -> None:
        if self.tty and not self.quiet:
            print()


# ----------------------------------------------------------------------------------------------
# Algorithm 1.


def collect(
    envs: Envs,
    model: nets.ActorCritic,
    rng: np.random.Generator,
    obs: np.ndarray,
    seg: Trajectories,
    step_count: int,
    config: Config,
) -> tuple[np.ndarray, list[tuple[float, int, int, int]]]:
    """Every thread acts for t_max steps ("Perform a_t according to policy pi(a_t|s_t; theta')").

    Fills ``seg`` (M = 1) in place, including the returns (with ``config.gamma`` and ``gae_lambda``);
    ``step_count`` is the env steps before it.
    -> (next observations, finished episodes as (return, length, thread, total env steps at its end)).
    """
    nsteps = seg.rewards.shape[2]
    episodes = []
    shared = model.arch == "shared"
    values = np.zeros((envs.num_envs, nsteps + 1)) if shared else None  # (N, T + 1): V(s_0) ... V(s_T)
    for t in range(nsteps):
        if shared:  # one pass of the shared trunk gives both heads (the Atari CNN: no second pass later)
            head, values[:, t] = model.forward(envs.normalize_obs(obs))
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
    seg.returns[:, 0] = nstep_returns(
        seg.rewards[:, 0], values, seg.terminated[:, 0], seg.truncated[:, 0], config.gamma, config.gae_lambda
    )
    return obs, episodes


def minibatch(seg: Trajectories, replay: ReplayBuffer | None, rng: np.random.Generator, config: Config) -> Trajectories:
    """Sec. III-B: the latest trajectory of every thread (always, first) plus --sample past ones per thread.

    The past ones are drawn before the latest is added, so they are distinct from it. -> (N, 1 + k, T, ...).
    """
    if replay is None:  # --buffer 0: the A2C baseline, on-policy
        return seg
    batch = seg
    if replay.size:
        batch = seg.concat(replay.sample(config.sample, rng, config.prioritized, config.temperature))
    replay.add(seg)  # Algorithm 1: "Add the trajectory into replay buffer"
    return batch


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


def learn(model: nets.ActorCritic, opt: nets.RMSProp, envs: Envs, batch: Trajectories, config: Config) -> dict:
    """The gradients of Algorithm 1 over the whole minibatch and one RMSProp step with clipping.

    Targets are the stored returns (``--correction none``, as the paper) or V-trace targets recomputed
    with the current network (``--correction vtrace``). Autoreset steps are left out.
    """
    obs = envs.normalize_obs(batch.obs)  # (N, M, T + 1, *obs_shape)
    returns, advantages, weights = batch.returns, None, None
    if config.correction == "vtrace":
        # A second forward pass, over every row (s_T too): the loss below runs its own over the valid rows.
        # One shared pass measured 5% faster on CartPole, but BLAS rounds a row differently in a batch of
        # another size, so it would no longer reproduce the V-trace runs in the README bit for bit.
        n, m, t1 = obs.shape[:3]
        head, values = model.forward(obs.reshape(-1, *envs.obs_shape))
        head = head.reshape(n, m, t1, -1)[:, :, :-1].reshape(n * m * (t1 - 1), -1)
        logp = model.dist(head).log_prob(batch.actions.reshape(n * m * (t1 - 1), *batch.actions.shape[3:]))
        log_ratio = logp.reshape(n, m, t1 - 1) - batch.logp
        returns, advantages, weights = vtrace(
            batch.rewards, values.reshape(n, m, t1), batch.terminated, batch.truncated, log_ratio, config.gamma
        )
    valid = batch.valid
    info = nets.a2c_loss(
        model,
        obs[:, :, :-1][valid],  # (B, *obs_shape), B = valid steps of the minibatch
        batch.actions[valid],
        returns[valid],
        advantages=None if advantages is None else advantages[valid],
        weights=None if weights is None else weights[valid],
        vf_coef=config.vf_coef,
        ent_coef=config.ent_coef,
    )
    flat_grads = {"all": model.flat_grads}  # every gradient, as one vector (ActorCritic.pack)
    grad_norm = nets.clip_grad_norm(flat_grads, config.max_grad_norm)
    if not (math.isfinite(info.loss) and math.isfinite(grad_norm)):
        raise FloatingPointError(f"non-finite loss {info.loss} or gradient norm {grad_norm}")
    opt.step(flat_grads)
    return {**dataclasses.asdict(info), "grad_norm": grad_norm}


def checkpoint_extra(
    config: Config, envs: Envs, replay: ReplayBuffer | None, rng: np.random.Generator, step: int, update: int
) -> dict[str, np.ndarray]:
    """Everything besides parameters and optimizer state that a resumed run needs."""
    return {
        **envs.state_dict(),
        **(replay.state_dict() if replay is not None else {}),
        "config": np.array(json.dumps(dataclasses.asdict(config))),
        "rng": np.array(json.dumps(rng.bit_generator.state)),
        "counters": np.array([step, update]),
    }


def build(config: Config, rng: np.random.Generator, training: bool = True) -> tuple[Envs, nets.ActorCritic]:
    """The vector env and the network for ``config``."""
    workers = training and bool(config.workers)  # evaluation and recording step in this process
    envs = Envs(
        config.env,
        config.nenvs,
        config.seed,
        norm_obs=config.norm_obs,
        norm_reward=config.norm_reward,
        gamma=config.gamma,
        workers=workers,
        fire_reset=config.fire_reset,
    )
    envs.training = training
    model = nets.ActorCritic(
        envs.obs_shape if envs.images else envs.obs_shape[0],
        envs.action_kind,
        envs.action_dim,
        rng,
        config.hidden,
        config.arch,
        config.activation,
        log_std_init=config.log_std_init,
        dtype=np.dtype(config.dtype),
    )
    return envs, model


def make_optimizer(model: nets.ActorCritic, config: Config) -> nets.RMSProp:
    """RMSProp over the model's one flat parameter vector (ActorCritic.pack)."""
    return nets.RMSProp({"all": model.flat_params}, config.lr, config.rms_alpha, config.rms_eps, config.rms_tf_like)


def read_checkpoint_config(path: str) -> dict:
    """The config stored in an A2CER checkpoint; InputError when the file is missing or unreadable."""
    if not os.path.isfile(path):
        raise InputError(f"checkpoint {path} does not exist: give the model.npz of a finished or saved run")
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["config"]))
    except Exception as e:  # a truncated zip, a foreign .npz, bad JSON: all mean "not our checkpoint"
        raise InputError(f"{path} is not a readable A2CER checkpoint ({type(e).__name__}: {e})") from None


def load_into(path: str, model: nets.ActorCritic, opt: nets.RMSProp | None, envs: Envs) -> dict[str, np.ndarray]:
    """Load a checkpoint into model, optimizer and env statistics; -> its other arrays. InputError if unfit."""
    stored = read_checkpoint_config(path)
    if stored.get("env") != envs.env_id:
        raise InputError(f"checkpoint {path} was trained on {stored.get('env')}, not {envs.env_id}")
    try:
        extra = nets.load_checkpoint(path, model, opt)
    except ValueError as e:
        raise InputError(str(e)) from None
    envs.load_state_dict(extra)
    return extra


def prepare_logdir(config: Config) -> None:
    """Refuse to replace an earlier run unless --overwrite (which removes its outputs) or --resume."""
    outputs = [os.path.join(config.logdir, f) for f in ("monitor.csv", "progress.csv", "summary.json", "config.json")]
    outputs.append(config.save)
    if config.resume:
        if not os.path.isfile(config.save):
            raise InputError(f"cannot resume {config.logdir}: it has no checkpoint {config.save}")
        return
    existing = [p for p in outputs if os.path.exists(p)]
    if existing and not config.overwrite:
        raise InputError(
            f"{config.logdir} already holds a run: pass --resume {config.logdir} to continue it, "
            "--overwrite to replace it, or choose another --logdir"
        )
    for p in existing:
        os.remove(p)


PHASES = ("acting", "env stepping", "replay sampling", "learning")  # where update_once spends its time


@dataclass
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


def start_run(config: Config) -> Run:
    """The envs, network, optimizer and replay buffer for a resolved ``config``; restored from its
    --load or --resume checkpoint (a resumed run goes on with the stored RNG, counters and replay lists).
    """
    rng = np.random.default_rng(config.seed)
    envs, model = build(config, rng)
    n, t = config.nenvs, config.nsteps
    replay = ReplayBuffer(config.buffer, n, t, envs) if config.buffer > 0 else None
    run = Run(
        config,
        rng,
        envs,
        model,
        make_optimizer(model, config),
        Trajectories.zeros(n, 1, t, envs),
        replay,
        n_updates=math.ceil(config.total_steps / (n * t)),
    )
    try:
        if config.load or config.resume:
            extra = load_into(config.save if config.resume else config.load, model, run.opt, envs)
            if config.resume:  # go on exactly where the checkpoint stopped, but for the env states
                rng.bit_generator.state = json.loads(str(extra["rng"]))
                run.step, run.update = (int(x) for x in extra["counters"])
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
    config, clock = run.config, run.seconds
    run.update += 1
    # Algorithm 1: "Reset gradient" / "Synchronize thread-specific parameters" - the threads share one
    # network, and learn() computes the gradients afresh, so there is nothing to reset or copy.
    t0, env_before = time.perf_counter(), run.envs.step_seconds
    run.obs, episodes = collect(run.envs, run.model, run.rng, run.obs, run.seg, run.step, config)
    run.step += config.nenvs * config.nsteps
    t1 = time.perf_counter()
    batch = minibatch(run.seg, run.replay, run.rng, config)
    t2 = time.perf_counter()
    run.opt.lr = learning_rate(config, run.update, run.n_updates)
    stats = learn(run.model, run.opt, run.envs, batch, config)  # "Replay the mini-batch and update the network"
    run.envs.update_obs_stats(run.seg.obs[:, 0, :-1].reshape(-1, *run.envs.obs_shape))  # (N * T, *obs_shape)
    t3 = time.perf_counter()
    env_seconds = run.envs.step_seconds - env_before
    clock["acting"] += t1 - t0 - env_seconds
    clock["env stepping"] += env_seconds
    clock["replay sampling"] += t2 - t1
    clock["learning"] += t3 - t2
    return episodes, stats


def save_run(run: Run) -> None:
    """Checkpoint the run to ``config.save`` (atomic; refused while any parameter is non-finite)."""
    extra = checkpoint_extra(run.config, run.envs, run.replay, run.rng, run.step, run.update)
    nets.save_checkpoint(run.config.save, run.model, run.opt, extra)


def train(config: Config) -> dict:
    """Run Algorithm 1 for ``config.total_steps`` steps; write the run outputs; return a summary dict.

    SIGINT and SIGTERM end the run after the current update with a checkpoint (``summary["signal"]``).
    A non-finite loss or gradient raises FloatingPointError; the last checkpoint written stays valid.
    """
    config = resolve(config)
    validate(config)
    prepare_logdir(config)
    stop: dict = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signal.Signals(signum).name

    with contextlib.ExitStack() as cleanup:  # undone in reverse order, however the run ends
        run = start_run(config)
        cleanup.callback(run.envs.close)
        preset = PRESETS.get(config.env, {})
        log = RunLog(config, preset, resume_step=run.step if config.resume else None)
        cleanup.callback(log.close)
        progress = ProgressLine(config.total_steps, config.quiet, run.step)
        cleanup.callback(progress.done)
        if not config.quiet:
            print(
                f"A2CER on {config.env}: {config.nenvs} threads x {config.nsteps} steps, "
                f"buffer {config.buffer}, sample {config.sample}"
            )
            if preset:
                print(f"preset for {config.env}: {preset} (explicit flags override it)")
            if run.replay is not None:
                print(f"replay storage: {run.replay.data.nbytes / 2**10:,.0f} KiB, preallocated (stays flat)")
            if config.resume:
                print(f"resuming {config.logdir} at step {run.step:,} (episodes in flight restart)")
        recent: deque = deque(log.kept_returns[-100:], maxlen=100)  # Sec. III-C: mean of the last 100 episodes
        for sig in (signal.SIGINT, signal.SIGTERM):
            cleanup.callback(signal.signal, sig, signal.signal(sig, on_signal))  # restores the old handler
        while run.update < run.n_updates and stop["signal"] is None:
            try:
                episodes, stats = update_once(run)
            except FloatingPointError as e:
                kept = f"the last good checkpoint is {config.save}" if os.path.exists(config.save) else "none saved"
                raise FloatingPointError(
                    f"training diverged at update {run.update} (step {run.step:,}): {e}; {kept}"
                ) from None
            log.episodes(episodes)
            recent.extend(e[0] for e in episodes)
            last = run.update == run.n_updates
            if run.update % config.log_interval == 0 or last:
                log.row(progress_row(run.step, run.update, progress, recent, stats))
            if run.update % config.save_interval == 0:
                save_run(run)
            progress.show(run.step, recent, force=last)
        save_run(run)
    summary = {
        "env": config.env,
        "logdir": config.logdir,
        "model": config.save,
        "steps": run.step,
        "updates": run.update,
        "episodes": sum(1 for _ in open(os.path.join(config.logdir, "monitor.csv"))) - 2,
        "return_mean_100": float(np.mean(recent)) if recent else None,
        "seconds": time.time() - progress.t0,
        "seconds_by_phase": {k: round(v, 3) for k, v in run.seconds.items()},
        "interrupted": stop["signal"] is not None,
        "signal": stop["signal"],
    }
    write_atomic(os.path.join(config.logdir, "summary.json"), json.dumps(summary, indent=2) + "\n")
    if not config.quiet:
        if stop["signal"]:
            print(f"stopped by {stop['signal']} at step {run.step:,}: checkpoint {config.save}, logs flushed")
            print(f"continue with: python a2cer.py --resume {config.logdir}")
        else:
            print(f"done: {run.step:,} steps, mean return of the last 100 episodes {summary['return_mean_100']}")
            print(f"outputs in {config.logdir}")
    return summary


def progress_row(step: int, update: int, progress: ProgressLine, recent: deque, stats: dict) -> dict:
    r = np.array(recent) if recent else np.array([np.nan])
    return {
        "step": step,
        "updates": update,
        "fps": progress.steps_per_second(step),
        "return_mean": r.mean(),
        "return_median": np.median(r),
        "return_min": r.min(),
        "return_max": r.max(),
        **{k: stats[k] for k in ("policy_loss", "value_loss", "entropy", "grad_norm", "explained_variance")},
    }


def load_policy(path: str, nenvs: int, seed: int, env: str | None = None) -> tuple[Config, Envs, nets.ActorCritic]:
    """The network and frozen env statistics of a checkpoint, with ``nenvs`` fresh envs seeded ``seed``."""
    stored = read_checkpoint_config(path)
    if env is not None and env != stored["env"]:
        raise InputError(f"checkpoint {path} was trained on {stored['env']}, not {env}")
    config = config_from_dict(stored, nenvs=nenvs, seed=seed)
    envs, model = build(config, np.random.default_rng(seed), training=False)
    load_into(path, model, None, envs)
    return config, envs, model


def evaluate(path: str, episodes: int, seed: int = 0, env: str | None = None) -> np.ndarray:
    """Run the saved policy's most likely action for ``episodes`` episodes; -> their raw returns.

    Normalisation statistics are the checkpoint's, frozen. Each of up to 16 parallel envs runs a
    fixed quota of episodes, so short episodes are not over-represented.
    """
    n = min(episodes, 16)
    _, envs, model = load_policy(path, n, seed, env)
    quota = np.array([episodes // n + (i < episodes % n) for i in range(n)])
    returns: list[float] = []
    done_count = np.zeros(n, dtype=int)
    obs = envs.reset()
    while (done_count < quota).any():
        step = envs.step(model.dist(model.policy(envs.normalize_obs(obs))).mode())
        for ret, _, thread in step.episodes:
            if done_count[thread] < quota[thread]:
                returns.append(ret)
            done_count[thread] += 1
        obs = step.obs
    envs.close()
    return np.array(returns)


def record_gif(path: str, gif: str, seed: int = 0, max_frames: int = 500, every: int = 2) -> int:
    """One episode of the saved policy (most likely action), every ``every``-th frame, as an animated GIF.

    Frames come from ``render_mode="rgb_array"`` and are drawn with matplotlib's Pillow writer; the GIF
    is written to a temporary file and renamed. -> the number of frames written.
    """
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    config, envs, model = load_policy(path, 1, seed)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame renders off-screen; no display needed
    try:
        kwargs, wrappers = atari_wrappers(config.env, config.fire_reset)
        env = gym.make(config.env, render_mode="rgb_array", **kwargs)
        for wrap in wrappers:  # the same preprocessing as training (Atari)
            env = wrap(env)
        fps = int(env.metadata.get("render_fps", 50))
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        for _ in range(max_frames):
            action = model.dist(model.policy(envs.normalize_obs(np.asarray(obs, dtype=envs.obs_dtype)[None]))).mode()[0]
            if envs.action_kind == "continuous":
                action = np.clip(action, envs.action_low, envs.action_high)
            obs, _, terminated, truncated, _ = env.step(action)
            frames.append(env.render())
            if terminated or truncated:
                break
        env.close()
    except Exception as e:  # no display library, no OpenGL for MuJoCo, ...
        raise InputError(f"cannot render {config.env} ({type(e).__name__}: {e})") from None
    envs.close()
    frames = frames[::every]
    height, width = frames[0].shape[:2]
    fig = plt.figure(figsize=(width / 200, height / 200), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.axis("off")
    image = ax.imshow(frames[0])
    tmp = f"{gif}.tmp{os.getpid()}.gif"
    writer = PillowWriter(fps=max(1, fps // every))
    with writer.saving(fig, tmp, dpi=100):
        for frame in frames:
            image.set_data(frame)
            writer.grab_frame()
    plt.close(fig)
    os.replace(tmp, gif)
    return len(frames)


# ----------------------------------------------------------------------------------------------
# Command line: a thin layer over Config, train and evaluate.


EXAMPLES = (
    """examples:
  python a2cer.py --env CartPole-v1 --buffer 10 --sample 5          replay, 10 kept and 5 replayed per thread
  python a2cer.py --env CartPole-v1 --buffer 0 --total-steps 300000  the A2C baseline
  python a2cer.py --env CartPole-v1 --buffer 0 --eval 10            evaluate that run's model.npz
presets: """
    + ", ".join(PRESETS)
    + """ have per-environment settings (see PRESETS in a2cer.py)."""
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="A2C with experience replay (the paper's Algorithm 1) in plain NumPy.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    docs, hints, defaults = field_docs(Config), typing.get_type_hints(Config), Config()
    for f in dataclasses.fields(Config):
        if f.name == "resume":
            continue  # --resume DIR, below
        flag, hint, default = f"--{f.name.replace('_', '-')}", hints[f.name], getattr(defaults, f.name)
        kw: dict = {"help": docs[f.name], "default": argparse.SUPPRESS}
        if f.name != "env":
            kw["help"] += f" (default: {default})"
        if hint in (bool, bool | None):
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is Literal:
            kw["choices"] = typing.get_args(hint)
        elif typing.get_origin(hint) is tuple:
            kw.update(type=int, nargs="+", metavar="SIZE")
        else:
            kw["type"] = type(default)
        parser.add_argument(flag, **kw)
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    parser.add_argument(
        "--eval",
        type=int,
        metavar="EPISODES",
        help="run the --load model (or <logdir>/model.npz) and report its return",
    )
    parser.add_argument("--record", metavar="FILE.gif", help="with --eval: also save one episode as an animated GIF")
    return parser


RESUME_OVERRIDES = {"total_steps", "quiet", "log_interval", "save_interval"}


def config_from_dict(stored: dict, **overrides) -> Config:
    """A Config from a config.json or checkpoint dict (lists back to tuples), with ``overrides``."""
    known = {f.name for f in dataclasses.fields(Config)}
    values = {k: v for k, v in stored.items() if k in known}
    values["hidden"] = tuple(values.get("hidden", Config.hidden))
    return Config(**{**values, **overrides})


def resume_config(logdir: str, **overrides) -> Config:
    """The settings of the run in ``logdir``, to continue it (only RESUME_OVERRIDES may change)."""
    unknown = set(overrides) - RESUME_OVERRIDES
    if unknown:
        flags = ", ".join(sorted(f"--{k.replace('_', '-')}" for k in unknown))
        raise InputError(f"--resume keeps the run's settings; {flags} cannot change (only --total-steps may)")
    path = os.path.join(logdir, "config.json")
    try:
        with open(path) as f:
            stored = json.load(f)["config"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"cannot resume {logdir}: no readable config.json ({type(e).__name__}: {e})") from None
    return config_from_dict(stored, **overrides, resume=True, overwrite=False, load="")


def main(argv: list[str] | None = None) -> int:
    args = vars(build_parser().parse_args(argv))
    episodes, resume_dir, gif = args.pop("eval", None), args.pop("resume", None), args.pop("record", None)
    env_given = "env" in args
    if "hidden" in args:
        args["hidden"] = tuple(args["hidden"])
    try:
        if resume_dir is not None:
            config = resume_config(resume_dir, **args)
        else:
            config = preset_config(args.pop("env", Config.env), **args)
        if gif and episodes is None:
            raise InputError("--record goes with --eval: python a2cer.py --load MODEL --eval 1 --record FILE.gif")
        if episodes is not None:
            if episodes < 1:
                raise InputError(f"--eval needs 1 or more episodes, got {episodes}")
            path = config.load or resolve(config).save
            returns = evaluate(path, episodes, config.seed, env=config.env if env_given else None)
            print(f"{path}: mean return {returns.mean():.2f} +/- {returns.std():.2f} over {len(returns)} episodes")
            if gif:
                print(f"wrote {gif} ({record_gif(path, gif, config.seed)} frames)")
            return 0
        summary = train(config)
    except InputError as e:
        print(f"a2cer.py: error: {e}", file=sys.stderr)
        return 2
    except FloatingPointError as e:
        print(f"a2cer.py: {e}", file=sys.stderr)
        return 1
    return 128 + signal.Signals[summary["signal"]].value if summary["signal"] else 0


if __name__ == "__main__":
    sys.exit(main())
