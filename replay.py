"""Sec. III-B of the paper: trajectories, the per-thread replay buffer and softmax prioritisation.

"For each thread, a replay buffer is created to store the past experience of the agent ... Each tuple in
the replay buffer is a single trajectory." A trajectory here is one pass of Algorithm 1's inner loop for
one thread: t_max steps, which may cross an episode end (the done flags say where). The minibatch of an
update is every thread's latest trajectory plus ``--sample`` past ones drawn from its own buffer
(``a2cer.minibatch``), before the latest is added (``a2cer.update_once``); "the latest trajectory is always
sampled", so with no past ones it is A2C.

    >>> import numpy as np
    >>> from envs import Envs
    >>> envs = Envs("CartPole-v1", 2, seed=1)
    >>> buffer = ReplayBuffer(capacity=3, n=2, t=5, envs=envs)          # 3 trajectories per thread
    >>> for _ in range(4):                                              # the 4th evicts the oldest
    ...     buffer.add(Trajectories.zeros(2, 1, 5, envs))
    >>> buffer.size, buffer.sample(2, np.random.default_rng(0), False, 1.0).rewards.shape
    (3, (2, 2, 5))
    >>> envs.close()
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from envs import Envs, InputError


@dataclass
class Trajectories:
    """M trajectories of T = t_max steps for each of N threads; every array is (N, M, T, ...).

    ``obs`` is raw (normalised at use) and has T + 1 rows, the last being the bootstrap observation s_T
    (Algorithm 1's s_t after the t_max steps).
    """

    obs: np.ndarray  # (N, M, T + 1, *obs_shape) raw observations (uint8 images, float64 vectors)
    actions: np.ndarray  # (N, M, T) ints, or (N, M, T, action_dim) unclipped Gaussian samples
    rewards: np.ndarray  # (N, M, T) training rewards (scaled if --norm-reward)
    terminated: np.ndarray  # (N, M, T) bool
    truncated: np.ndarray  # (N, M, T) bool
    valid: np.ndarray  # (N, M, T) bool: False on the NEXT_STEP autoreset steps (never trained on)
    logp: np.ndarray  # (N, M, T) log mu(a|s) of the behaviour policy that acted
    returns: np.ndarray  # (N, M, T) Algorithm 1's R at each step, from collection time (not the episode's return)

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
        """The arrays by field name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def take(self, idx: np.ndarray) -> Trajectories:
        """Per-thread selection: idx (N, k) indices into M -> Trajectories with M = k."""
        rows = np.arange(idx.shape[0])[:, None]
        return Trajectories(**{k: v[rows, idx] for k, v in self.arrays().items()})

    def concat(self, other: Trajectories) -> Trajectories:
        """Both sets of trajectories along M: (N, M1, ...) and (N, M2, ...) -> (N, M1 + M2, ...)."""
        return Trajectories(**{k: np.concatenate([v, getattr(other, k)], axis=1) for k, v in self.arrays().items()})

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in self.arrays().values())


class ReplayBuffer:
    """Sec. III-B: "for each thread, a replay buffer is created" holding its last ``capacity`` trajectories.

    Storage is one preallocated ring of shape (N, capacity, T, ...) (obs T + 1): slot ``pos`` is overwritten next,
    so the oldest trajectory is dropped first. Thread i samples only from row i. ``sample`` draws k
    distinct past trajectories per thread, uniformly or with the softmax priority of Sec. IV-B:

        p_j = exp((G_j - max G) / tau) / sum_l exp((G_l - max G) / tau),   tau = --temperature,

    G_j is R at the trajectory's first step: our stand-in for "the return of the entire trajectory" that
    Sec. III-B stores with it. It sums the discounted rewards up to the trajectory's first episode end (then
    adds nothing at a terminal, the discounted V(final obs) at a time limit), or else to its last step plus
    the discounted V(s_T), by the critic of the time it was collected (a lambda-return with --gae-lambda < 1),
    in the trainer's reward units (--norm-reward scales them); it is not recomputed, whatever --correction does.
    A trajectory that starts on an autoreset step (reward 0, never trained on) has G = gamma R of its next step
    (at --gae-lambda 1).
    So G mostly ranks how far a trajectory is from a terminal: on CartPole (reward 1 a step) one that ends in
    the pole's fall after a step has G = 1, one in mid-episode about the critic's value of its states.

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

    def sample(self, k: int, rng: np.random.Generator, prioritized: bool, temperature: float) -> Trajectories:
        """k distinct stored trajectories per thread (all of them while fewer are stored). -> M = min(k, size)."""
        n = self.data.obs.shape[0]
        k = min(k, self.size)
        if prioritized:  # Sec. III-B: "we applied the softmax to the reward function"
            g = self.data.returns[:, : self.size, 0]  # (N, size): G_j
            keys = (g - g.max(axis=1, keepdims=True)) / temperature + rng.gumbel(size=g.shape)
        else:
            keys = rng.random((n, self.size))
        idx = np.argsort(-keys, axis=1, kind="stable")[:, :k]  # (N, k) top-k keys
        return self.data.take(idx)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The stored trajectories and the ring position, for the checkpoint."""
        arrays = {f"replay/{k}": v for k, v in self.data.arrays().items()}
        return {**arrays, "replay/pos_size": np.array([self.pos, self.size])}

    def load_state_dict(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore what ``state_dict`` gave; InputError when the checkpoint's buffer has another shape."""
        for k, v in self.data.arrays().items():
            stored = arrays.get(f"replay/{k}")
            if stored is None or stored.shape != v.shape:
                raise InputError(f"the checkpoint's replay buffer does not fit this run ({k})")
            v[...] = stored
        pos, size = (int(x) for x in arrays["replay/pos_size"])
        if not (0 <= pos < self.capacity and 0 <= size <= self.capacity):
            raise InputError(
                f"the checkpoint's replay position {pos} and size {size} do not fit a buffer of {self.capacity}"
            )
        self.pos, self.size = pos, size
