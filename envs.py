"""Synchronous vectorized Gymnasium environments: the paper's parallel "threads" (Algorithm 1).

``Envs`` steps N copies of one Gymnasium environment in lock-step (in this process, or with
``workers=True`` one worker process per copy, Gymnasium's ``AsyncVectorEnv``, so that a slow
emulator uses the second core), keeps every finished episode's
return, length and thread index, clips Gaussian actions to the action bounds, and holds the running
statistics for observation normalisation and return-based reward scaling.

Autoreset mode: NEXT_STEP, Gymnasium 1.x's default and the only mode of its NumPy
``CartPoleVectorEnv`` (about 3x faster than a ``SyncVectorEnv`` of CartPoles, same dynamics). After a
step in which member i terminated or was truncated, the observation returned is that episode's final
observation; member i's *next* step ignores its action and returns the first observation of a new
episode with reward 0. ``Envs.step`` reports such steps in ``StepResult.reset_step`` and the trainer
never trains on them (``Envs`` refuses a vector env in another mode). In exchange the final observation
is always the rollout's next row, so on a truncation the bootstrap V(final obs) is the critic's value of a
row the trainer already holds (from the acting pass with a shared trunk, the batched value pass otherwise).

Normalisation is done here rather than with Gymnasium's ``NormalizeObservation`` wrapper so that the
trainer (and the replay buffer) keep the raw observations and normalise them at use with the current
statistics: stored trajectories stay valid while the statistics move.

Example:
    >>> envs = Envs("CartPole-v1", num_envs=2, seed=0)
    >>> envs.reset().shape
    (2, 4)
    >>> envs.step(np.array([0, 1])).reward
    array([1., 1.])
"""

from __future__ import annotations

import atexit
import contextlib
import difflib
import importlib.util
import os
import re
import signal
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation, TransformObservation

try:  # Atari is an optional extra (requirements-atari.txt)
    import ale_py

    gym.register_envs(ale_py)
except ImportError:
    ale_py = None


class InputError(ValueError):
    """Bad input from the user (an env id, a flag, a checkpoint): the CLI prints it on one line and exits 2."""


def is_mujoco(env_id: str) -> bool:
    """True for the Gymnasium MuJoCo environments (Hopper-v5, ...)."""
    spec = check_env_id(env_id)
    return isinstance(spec.entry_point, str) and "gymnasium.envs.mujoco" in spec.entry_point


def is_atari(env_id: str) -> bool:
    """True for the Arcade Learning Environment games (PongNoFrameskip-v4, ALE/Pong-v5, ...)."""
    spec = check_env_id(env_id)
    return isinstance(spec.entry_point, str) and spec.entry_point.startswith("ale_py")


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registry entry of ``env_id``, or an InputError naming the closest registered ids."""
    try:
        return gym.spec(env_id)
    except gym.error.Error:
        makeable = makeable_ids()
        close = difflib.get_close_matches(env_id, makeable, n=4, cutoff=0.75)
        game = ATARI_ID.match(env_id)
        preferred = f"{game[2]}NoFrameskip-v4" if game else None  # the presets' kind of Atari id, first
        if preferred in makeable:
            close = [preferred, *(i for i in close if i != preferred)][:4]
        if ale_py is None and not close and game:
            raise InputError(f"{env_id} looks like an Atari game: pip install -r requirements-atari.txt") from None
        hint = f"; did you mean {', '.join(close)}?" if close else "; see gymnasium.pprint_registry()"
        raise InputError(f"unknown environment id {env_id!r}{hint}") from None


ATARI_ID = re.compile(r"^(ALE/)?([A-Z][A-Za-z]+?)(NoFrameskip|Deterministic)?-v[045]$")
"""Atari ids as ale-py registers them (PongNoFrameskip-v4, Breakout-v4, ALE/Pong-v5); group 2 is the game."""


OPTIONAL_MODULES = {"jax": "jax", "box2d": "Box2D"}
"""Words in an entry point -> the module it needs (phys2d/ and tabular/ envs need JAX, box2d ones Box2D)."""


def makeable_ids() -> list[str]:
    """The registered ids that this installation can make: an entry point given as a module path (not the
    mujoco-py error stub of Hopper-v2/v3), whose optional dependency, if any, is installed."""
    missing = [word for word, module in OPTIONAL_MODULES.items() if importlib.util.find_spec(module) is None]
    return [
        env_id
        for env_id, spec in gym.registry.items()
        if isinstance(spec.entry_point, str) and not any(w in spec.entry_point.lower() for w in missing)
    ]


class FireReset(gym.Wrapper):
    """Press FIRE after a reset and after every lost life: Breakout's ball waits for it.

    As OpenAI baselines' ``FireResetEnv`` (which its episodic-life reset also runs after a lost life),
    but one press; after a lost life its reward is added to the step's, so the score stays whole (reset drops the
    reward of its press, at the serve). The presses are the emulator's steps (4 frames each), not the agent's.
    """

    FIRE = 1  # the ALE's action index of FIRE in every game that has it

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.lives = 0

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        obs, _, terminated, truncated, info = self.env.step(self.FIRE)
        if terminated or truncated:  # a game over at its first frames: start again without the press
            obs, info = self.env.reset(**kwargs)
        self.lives = info["lives"]
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = info["lives"]  # the ALE's count, as Envs reads it for the episodic-life terminal
        if lives < self.lives and not (terminated or truncated):  # a life lost, the game goes on
            obs, fire_reward, terminated, truncated, info = self.env.step(self.FIRE)
            reward += fire_reward
        self.lives = lives
        return obs, reward, terminated, truncated, info


def check_fire_action(env_id: str) -> None:
    """Raise InputError unless the game's action 1 is FIRE (asked of one emulator, here, not in a worker)."""
    env = gym.make(env_id)
    meanings = env.unwrapped.get_action_meanings()
    env.close()
    if len(meanings) <= FireReset.FIRE or meanings[FireReset.FIRE] != "FIRE":
        raise InputError(f"--fire-reset: {env_id} has no FIRE action (its actions: {', '.join(meanings)})")


def atari_wrappers(env_id: str, fire_reset: bool = False) -> tuple[dict, list]:
    """(make kwargs, wrappers) of the DeepMind preprocessing for an Atari id, nothing for other ids.

    No-op starts (up to 30), frame skip 4 with max-pooling of the last two frames, 84x84 grayscale,
    with ``fire_reset`` FIRE pressed after a reset or a lost life (``FireReset``), a stack of the last 4
    frames, channels last as in OpenAI baselines: (84, 84, 4) uint8 (the layout ``nets.Conv2d`` is fast
    with). The emulator's own frame skip is turned off so that the wrapper's applies. Episodic life and
    reward clipping are done by ``Envs`` (training only).
    """
    if not is_atari(env_id):
        if fire_reset:
            raise InputError(f"--fire-reset is for Atari games; {env_id} is not one")
        return {}, []
    if fire_reset:
        check_fire_action(env_id)
    stacked = spaces.Box(0, 255, (84, 84, 4), np.uint8)
    wrappers = [lambda env: AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84)]
    if fire_reset:
        wrappers.append(FireReset)
    wrappers += [
        lambda env: FrameStackObservation(env, 4),  # (4, 84, 84)
        lambda env: TransformObservation(env, lambda obs: np.moveaxis(obs, 0, -1), stacked),  # a view
    ]
    return {"frameskip": 1}, wrappers


def make_vector_env(
    env_id: str, num_envs: int, workers: bool = False, fire_reset: bool = False
) -> gym.vector.VectorEnv:
    """Gymnasium's NumPy vector env where the id has one (CartPole), a ``SyncVectorEnv`` otherwise, or
    with ``workers`` an ``AsyncVectorEnv`` (one forked process per env, observations in shared memory), made
    inside ``signals_held`` (``Envs`` does): the workers ignore SIGINT and SIGTERM.
    """
    spec = check_env_id(env_id)
    mode = "vector_entry_point" if spec.vector_entry_point is not None else "sync"
    kwargs, wrappers = atari_wrappers(env_id, fire_reset)
    if wrappers:
        kwargs["wrappers"] = wrappers
    if workers:
        mode, kwargs["vector_kwargs"] = "async", {"context": "fork"}  # forked workers inherit signals_held's handler
    try:
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, **kwargs)
    except gym.error.DependencyNotInstalled as e:
        need = "pip install -r requirements-atari.txt" if wrappers else "pip install -r requirements.txt"
        raise InputError(f"{env_id} needs a package that is not installed: {need} ({e})") from None


@contextlib.contextmanager
def signals_held(signals: tuple[int, ...]) -> Iterator[None]:
    """``signals`` recorded, not acted on, inside the block, then raised: a Ctrl-C while worker processes are forked
    is not lost. Forked inside it, the workers keep the recording handler, so they ignore the signals for good (a
    Ctrl-C reaches the whole process group: the trainer stops, checkpoints and closes the workers itself)."""
    held: list[int] = []
    previous = {s: signal.signal(s, lambda signum, _: held.append(signum)) for s in signals}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in held:
            signal.raise_signal(s)


def kill_workers(vector_env: gym.vector.VectorEnv, owner: int) -> None:
    """The worker processes of a vector env never closed, in process ``owner``, once its ``Envs`` is garbage-collected
    or at the exit (``Envs.end_workers``): they ignore SIGTERM, so multiprocessing would wait for them forever, and a
    step cut short (a Ctrl-C) leaves Gymnasium's own close waiting for results already taken. Killed, they end at once
    (and are reaped); the env counts as closed (its ``__del__`` does nothing). Nothing in a child that ``os.fork`` made:
    the workers are its parent's, and nothing for a vector env without workers (its own ``__del__`` closes it)."""
    processes = getattr(vector_env, "processes", ())
    if os.getpid() != owner or not processes:
        return
    for process in processes:  # all killed first: a second Ctrl-C in a join leaves none running
        process.kill()
    for process in processes:
        process.join()
    vector_env.closed = True


class RunningMeanStd:
    """Running mean and variance of a stream of batches (Chan et al.'s parallel update).

    shape: the shape of one sample; ``update(x)`` takes x of shape (B, *shape).
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = epsilon

    def update(self, x: np.ndarray) -> None:
        batch_mean, batch_var, n = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta * delta * self.count * n / total
        self.var = m2 / total
        self.count = total


@dataclass
class StepResult:
    """What one lock-step of all N members returns (N = number of threads)."""

    obs: np.ndarray
    """(N, *obs_shape) raw observations; after a done, the episode's final observation."""
    reward: np.ndarray
    """(N,) rewards used for training (scaled when reward scaling is on)."""
    terminated: np.ndarray
    """(N,) bool: the episode ended in a terminal state, or (Atari, training) a life was lost: R = 0 after it."""
    truncated: np.ndarray
    """(N,) bool: the episode hit its time limit (bootstrap from V(final obs), not 0)."""
    reset_step: np.ndarray
    """(N,) bool: this step was the NEXT_STEP autoreset (action ignored); never trained on."""
    episodes: list[tuple[float, int, int]] = field(default_factory=list)
    """(return, length, thread) of every episode that ended in this step, raw rewards."""


class Envs:
    """N Gymnasium environments stepped in lock-step, with episode statistics and normalisation.

    Member i is seeded with ``seed + i`` (CartPoleVectorEnv has one generator for all members, seeded
    with ``seed``). ``norm_obs`` keeps running observation statistics that the trainer updates with
    ``update_obs_stats``; ``norm_reward`` divides rewards by the running std of the discounted return
    (as Stable-Baselines3's VecNormalize). Both are frozen by ``training=False``.
    """

    OBS_CLIP = 10.0
    REWARD_CLIP = 10.0

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        seed: int,
        norm_obs: bool = False,
        norm_reward: bool = False,
        gamma: float = 0.99,
        workers: bool = False,
        fire_reset: bool = False,
    ):
        self.env_id = env_id
        with signals_held((signal.SIGINT, signal.SIGTERM) if workers else ()):  # raised once the exit hook is set
            self.env = make_vector_env(env_id, num_envs, workers, fire_reset)
            # An Envs never closed: its workers killed once it is garbage-collected, or at the exit (atexit's order:
            # before multiprocessing's own hook, which would wait for them forever; a finalize's could come after it)
            self.end_workers = weakref.finalize(self, kill_workers, self.env, os.getpid())
            self.end_workers.atexit = False
            if workers:
                atexit.register(self.end_workers)
        if (mode := self.env.metadata.get("autoreset_mode")) != gym.vector.AutoresetMode.NEXT_STEP:
            # step() reads a NEXT_STEP reset row after every episode end (module docstring)
            raise self.refused(f"{env_id}'s vector env autoresets in mode {mode}; the trainer needs NEXT_STEP")
        self.num_envs = num_envs
        self.seed = seed
        obs_space, act_space = self.env.single_observation_space, self.env.single_action_space
        self.images = isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 3 and obs_space.dtype == np.uint8
        if not (isinstance(obs_space, spaces.Box) and (len(obs_space.shape) == 1 or self.images)):
            raise self.refused(f"{env_id} has observation space {obs_space}; supported: a 1-D Box, uint8 images")
        if self.images and norm_obs:
            raise self.refused(f"{env_id} has image observations (scaled to [0, 1]): drop --norm-obs")
        if isinstance(act_space, spaces.Discrete):
            self.action_kind, self.action_dim = "discrete", int(act_space.n)
        elif isinstance(act_space, spaces.Box) and len(act_space.shape) == 1:
            self.action_kind, self.action_dim = "continuous", int(act_space.shape[0])
            self.action_low, self.action_high = act_space.low, act_space.high
        else:
            raise self.refused(f"{env_id} has action space {act_space}; supported: Discrete and a 1-D Box")
        self.obs_shape: tuple[int, ...] = tuple(int(d) for d in obs_space.shape)
        self.obs_dtype = np.uint8 if self.images else np.float64  # images stay uint8, 8x smaller in replay
        self.atari = is_atari(env_id)
        self.lives = np.zeros(num_envs, dtype=np.int64)
        self.gamma = gamma
        self.training = True
        self.obs_rms = RunningMeanStd(self.obs_shape) if norm_obs else None
        self.ret_rms = RunningMeanStd() if norm_reward else None
        self.discounted_return = np.zeros(num_envs)
        self.episode_return = np.zeros(num_envs)
        self.episode_length = np.zeros(num_envs, dtype=np.int64)
        self.prev_done = np.zeros(num_envs, dtype=bool)
        self.step_seconds = 0.0  # wall time spent inside the Gymnasium vector env's step

    def refused(self, message: str) -> InputError:
        """The error for an env the trainer cannot use, its vector env (and worker processes) closed first."""
        self.close()
        return InputError(message)

    def reset(self) -> np.ndarray:
        """Start every member's first episode. -> (N, *obs_shape) raw observations."""
        obs, info = self.env.reset(seed=self.seed)  # SyncVectorEnv seeds member i with seed + i
        self.episode_return[:] = 0.0
        self.episode_length[:] = 0
        self.discounted_return[:] = 0.0
        self.prev_done = np.zeros(self.num_envs, dtype=bool)  # a new array: step hands the old one out
        self.lives[:] = info.get("lives", 0)
        return np.asarray(obs, dtype=self.obs_dtype)

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every member once. actions: (N,) ints or (N, action_dim) unclipped Gaussian samples."""
        if self.action_kind == "continuous":
            actions = np.clip(actions, self.action_low, self.action_high)
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.step_seconds += time.perf_counter() - t0
        reward = np.asarray(reward, dtype=np.float64)
        terminated, truncated = np.asarray(terminated, dtype=bool), np.asarray(truncated, dtype=bool)
        reset_step, done = self.prev_done, terminated | truncated  # prev_done is replaced, never changed
        self.prev_done = done

        # Per-thread episode statistics on the raw rewards; a reset step starts the next episode.
        live = ~reset_step
        self.episode_return += reward * live
        self.episode_length += live
        ended = done.nonzero()[0]
        episodes = [(float(self.episode_return[i]), int(self.episode_length[i]), int(i)) for i in ended]
        if len(ended):
            self.episode_return[ended] = 0.0
            self.episode_length[ended] = 0

        if self.atari and self.training:
            # DeepMind training conventions: a lost life is terminal for the returns (the game goes on,
            # so no reset step follows), and rewards are clipped to their sign; monitor.csv keeps the score.
            lives = np.asarray(info["lives"], dtype=np.int64)
            terminated = terminated | ((lives < self.lives) & ~done & ~reset_step)
            self.lives = lives
            reward = np.sign(reward)
        if self.ret_rms is not None:
            reward = self.scale_reward(reward, done, live)
        return StepResult(np.asarray(obs, dtype=self.obs_dtype), reward, terminated, truncated, reset_step, episodes)

    def scale_reward(self, reward: np.ndarray, done: np.ndarray, live: np.ndarray) -> np.ndarray:
        """r / std(discounted return), clipped; the running return restarts at every episode end.

        Only ``live`` members (N,) feed the statistics: a NEXT_STEP reset step is no step of an episode
        (VecNormalize, with same-step autoreset, has none), and its return of 0 would shrink the variance.
        """
        self.discounted_return = self.discounted_return * self.gamma + reward
        if self.training:
            counted = self.discounted_return[live]
            if counted.size:
                self.ret_rms.update(counted)
        self.discounted_return[done] = 0.0
        return np.clip(reward / np.sqrt(self.ret_rms.var + 1e-8), -self.REWARD_CLIP, self.REWARD_CLIP)

    def update_obs_stats(self, obs: np.ndarray) -> None:
        """Add a batch of raw observations (..., *obs_shape) to the running statistics (while training)."""
        if self.obs_rms is not None and self.training:
            self.obs_rms.update(obs.reshape(-1, *self.obs_shape))  # (B, *obs_shape)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """(..., *obs_shape) raw -> normalised with the current statistics and clipped (or unchanged)."""
        if self.obs_rms is None:
            return obs
        z = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8)
        return np.clip(z, -self.OBS_CLIP, self.OBS_CLIP)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The normalisation statistics as arrays, for the checkpoint."""
        out = {}
        for name, rms in (("obs_rms", self.obs_rms), ("ret_rms", self.ret_rms)):
            if rms is not None:
                out.update({f"{name}/mean": rms.mean, f"{name}/var": rms.var, f"{name}/count": np.array(rms.count)})
        return out

    def load_state_dict(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore the statistics saved by ``state_dict``; InputError when the checkpoint lacks them."""
        if self.obs_rms is None and "obs_rms/mean" in arrays:
            raise InputError("the checkpoint was trained with --norm-obs: pass --norm-obs to use it")
        for name, rms in (("obs_rms", self.obs_rms), ("ret_rms", self.ret_rms)):
            if rms is None:
                continue
            if f"{name}/mean" not in arrays:
                raise InputError(f"the checkpoint has no {name} statistics: it was trained without that normalisation")
            shapes = [
                arrays[f"{name}/{k}"].shape if f"{name}/{k}" in arrays else None for k in ("mean", "var", "count")
            ]
            if shapes != [rms.mean.shape, rms.mean.shape, ()]:  # edited by hand: one line, not a TypeError at float()
                want = f"{rms.mean.shape} twice and a number"
                raise InputError(f"the checkpoint's {name} (mean, var, count) has shapes {shapes}, not {want}")
            rms.mean, rms.var = arrays[f"{name}/mean"].copy(), arrays[f"{name}/var"].copy()
            rms.count = float(arrays[f"{name}/count"])

    def close(self) -> None:
        if getattr(self.env, "_state", None) not in (None, gym.vector.async_vector_env.AsyncState.DEFAULT):
            kill_workers(self.env, os.getpid())  # a step or reset cut short: Gymnasium's close would wait forever
        self.env.close()
        self.end_workers.detach()  # closed: nothing left to do at its collection or the exit
        atexit.unregister(self.end_workers)
