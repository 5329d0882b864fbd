"""Hand-written actor-critic networks for A2CER: layers, distributions, the A2C loss and RMSProp.

Everything here is plain NumPy with manual backpropagation, so every gradient of the paper's
Algorithm 1 can be read line by line (and every one is checked against finite differences in
``tests/test_nets.py``). The layers follow the CS231n convention: ``forward(x) -> out`` keeps a cache,
``backward(dout) -> dx`` fills ``grads``, a dict keyed like ``params``. Gradients are written in place
into preallocated arrays, so a model's ``params`` and ``grads`` dicts hold the same array objects for
its whole life and the optimizer can update them in place.

Example:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> model = ActorCritic(obs_shape=4, action_kind="discrete", action_dim=2, rng=rng)
    >>> logits, values = model.forward(np.zeros((3, 4)))
    >>> logits.shape, values.shape
    ((3, 2), (3,))
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

LOG_2PI = float(np.log(2.0 * np.pi))

COPY_THREADS = 1
"""Threads of Conv2d's im2col copy and col2im's additions, which the BLAS does not run: ``runs.use_blas_threads`` sets
as many as the matrix products run in. The numbers are the same for any count (``over_batch``)."""


def over_batch(fn: Callable[[slice], None], batch: int) -> None:
    """``fn(part)`` for up to ``COPY_THREADS`` contiguous parts of ``range(batch)`` at once, the first in this thread,
    each other one in a thread of its own (NumPy's copies and additions release the GIL). The plain form: ``fn(slice(0,
    batch))``, the same bits when ``fn`` computes each observation alone. Errors: once all parts are done, in order."""
    n = min(COPY_THREADS, batch // 32)  # parts of 32 observations at least: at 16 a thread costs more than it saves
    if n < 2:
        return fn(slice(0, batch))
    parts = [slice(batch * i // n, batch * (i + 1) // n) for i in range(n)]
    with ThreadPoolExecutor(n - 1, thread_name_prefix="nets-copy") as pool:  # done with the call: no thread is left
        others = [pool.submit(fn, part) for part in parts[1:]]
        fn(parts[0])
    for other in others:
        other.result()


def orthogonal(shape: tuple[int, int], gain: float, rng: np.random.Generator) -> np.ndarray:
    """An orthogonal matrix of ``shape`` scaled by ``gain`` (Saxe et al. 2014, as in OpenAI baselines)."""
    a = rng.standard_normal(shape)
    u, _, vt = np.linalg.svd(a, full_matrices=False)
    q = u if u.shape == shape else vt
    return gain * q


class Linear:
    """Affine layer ``out = x @ W + b``. x: (B, n_in) -> out: (B, n_out); W: (n_in, n_out), b: (n_out,).

    ``input_grad=False`` skips dx (a first layer, whose input is the observation), as in ``Conv2d``.
    """

    def __init__(
        self, n_in: int, n_out: int, gain: float, rng: np.random.Generator, dtype=np.float64, input_grad: bool = True
    ):
        self.params = {"W": orthogonal((n_in, n_out), gain, rng).astype(dtype), "b": np.zeros(n_out, dtype=dtype)}
        self.grads = {k: np.zeros_like(v) for k, v in self.params.items()}
        self.x: np.ndarray | None = None
        self.input_grad = input_grad

    def forward(self, x: np.ndarray) -> np.ndarray:
        self.x = x
        out = x @ self.params["W"]
        return np.add(out, self.params["b"], out=out)  # x @ W + b, without a second array

    def backward(self, dout: np.ndarray) -> np.ndarray | None:
        np.matmul(self.x.T, dout, out=self.grads["W"])  # (n_in, n_out)
        np.add.reduce(dout, axis=0, out=self.grads["b"])  # (n_out,): the sum over the batch, as np.sum
        if not self.input_grad:
            return None
        if self.params["W"].shape[1] == 1:  # one output (V, a 1-D Gaussian): dout @ W.T is an outer product,
            return dout * self.params["W"].T + 0.0  # 3x faster so; + 0.0 turns -0.0 into matmul's +0.0 (same bits)
        return dout @ self.params["W"].T  # (B, n_in)


class Tanh:
    """Elementwise ``tanh``; backward uses ``1 - out^2``. Shapes are kept."""

    params: dict = {}
    grads: dict = {}

    def forward(self, x: np.ndarray) -> np.ndarray:
        self.out = np.tanh(x)
        return self.out

    def backward(self, dout: np.ndarray) -> np.ndarray:
        dx = np.square(self.out)  # dout * (1 - out^2), in one new array
        return np.multiply(dout, np.subtract(1.0, dx, out=dx), out=dx)


class ReLU:
    """Elementwise ``max(0, x)``; the gradient at 0 is taken as 0. Shapes are kept."""

    params: dict = {}
    grads: dict = {}

    def forward(self, x: np.ndarray) -> np.ndarray:
        self.mask = x > 0
        return x * self.mask

    def backward(self, dout: np.ndarray) -> np.ndarray:
        return dout * self.mask


ACTIVATIONS = {"tanh": Tanh, "relu": ReLU}


class Conv2d:
    """2-D convolution (cross-correlation), no padding, channels last. x: (B, H, W, C) -> out: (B, H', W', F).

    H' = (H - k) // stride + 1 (likewise W'); W: (k, k, C, F) (TensorFlow's layout, as in OpenAI
    baselines), b: (F,). Forward is im2col: the strided windows of x (``sliding_window_view``) copied
    once into a (B H' W', k k C) matrix and multiplied by W as a (k k C, F) matrix. Channels last keeps
    that copy fast (runs of k C contiguous numbers) and the output needs no transpose. Backward reuses
    the matrix for dW, and for dx adds dout W^T back onto every input position a window covered
    (col2im, one strided slice per kernel offset, 16 observations at a time so that their part of dx stays
    in cache: the same sums in the same order); ``input_grad=False`` skips dx (the first layer, whose input is
    the observation). im2col and col2im run on parts of the batch in ``COPY_THREADS`` threads at once (``over_batch``),
    as the matrix products run in the BLAS threads. ``x_scale`` multiplies x as it is copied (the first layer of
    ``cnn``: uint8 pixels to [0, 1] in one pass, the bits of converting, then multiplying). The matrix is in W's dtype.
    Orthogonal init on the (k k C, F) matrix, as in baselines.
    """

    def __init__(
        self, c_in: int, c_out: int, k: int, stride: int, gain: float, rng: np.random.Generator, dtype=np.float64,
        input_grad: bool = True, x_scale: float = 1.0,
    ):  # fmt: skip
        self.k, self.stride, self.input_grad, self.x_scale = k, stride, input_grad, np.dtype(dtype).type(x_scale)
        w = orthogonal((k * k * c_in, c_out), gain, rng).reshape(k, k, c_in, c_out)
        self.params = {"W": w.astype(dtype), "b": np.zeros(c_out, dtype=dtype)}
        self.grads = {name: np.zeros_like(v) for name, v in self.params.items()}

    def forward(self, x: np.ndarray) -> np.ndarray:
        k, s = self.k, self.stride
        windows = sliding_window_view(x, (k, k), axis=(1, 2))[:, ::s, ::s].transpose(0, 1, 2, 4, 5, 3)  # a view
        self.x_shape = x.shape[1:]  # (H, W, C): no batch (ActorCritic.join_passes)
        cols = np.empty(windows.shape, self.x_scale.dtype)  # (B, H', W', k, k, C); im2col: windows.reshape(-1, k k C)
        if self.x_scale == 1:  # a copy is faster than a product by 1
            over_batch(lambda part: np.copyto(cols[part], windows[part]), len(x))
        else:
            over_batch(lambda part: np.multiply(windows[part], self.x_scale, out=cols[part]), len(x))
        self.cols = cols.reshape(-1, k * k * x.shape[3])  # (B H' W', k k C)
        out = self.cols @ self.params["W"].reshape(self.cols.shape[1], -1)  # (B H' W', F)
        np.add(out, self.params["b"], out=out)  # + b, without a second array
        return out.reshape(*windows.shape[:3], -1)

    def backward(self, dout: np.ndarray) -> np.ndarray | None:
        d_out = dout.reshape(-1, dout.shape[3])  # (B H' W', F)
        np.matmul(self.cols.T, d_out, out=self.grads["W"].reshape(self.cols.shape[1], -1))  # (k k C, F)
        np.sum(d_out, axis=0, out=self.grads["b"])
        if not self.input_grad:
            return None
        (b, h_out, w_out, _), c, k = dout.shape, self.x_shape[2], self.k
        d_cols = (d_out @ self.params["W"].reshape(self.cols.shape[1], -1).T).reshape(b, h_out, w_out, k, k, c)
        dx = np.zeros((b, *self.x_shape), dtype=dout.dtype)
        over_batch(lambda part: self.col2im(dx[part], d_cols[part]), b)
        return dx if self.x_scale == 1 else np.multiply(dx, self.x_scale, out=dx)

    def col2im(self, dx: np.ndarray, d_cols: np.ndarray, block: int = 16) -> None:
        """dx (B, H, W, C) += each window's gradient d_cols (B, H', W', k, k, C) where it was taken, by blocks."""
        k, s, (h_out, w_out) = self.k, self.stride, d_cols.shape[1:3]
        for first in range(0, len(dx), block):
            dx_b, d_b = dx[first : first + block], d_cols[first : first + block]  # views
            for i in range(k):  # window offset (i, j) of output (h, w) is input (h s + i, w s + j)
                for j in range(k):
                    dx_b[:, i : i + s * (h_out - 1) + 1 : s, j : j + s * (w_out - 1) + 1 : s] += d_b[:, :, :, i, j]


class Flatten:
    """(B, ...) -> (B, prod(...)); backward restores the shape."""

    params: dict = {}
    grads: dict = {}

    def forward(self, x: np.ndarray) -> np.ndarray:
        self.shape = x.shape[1:]
        return x.reshape(x.shape[0], -1)

    def backward(self, dout: np.ndarray) -> np.ndarray:
        return dout.reshape(-1, *self.shape)


class Sequential:
    """Layers applied in order. Parameters are keyed ``"<i>.W"``, ``"<i>.b"``, ``i`` the index of the
    layer among those that have parameters; ``mlp`` and ``cnn`` build the two kinds this project uses."""

    def __init__(self, layers: list):
        self.layers = layers
        self.param_layers = [layer for layer in layers if layer.params]

    @property
    def params(self) -> dict[str, np.ndarray]:
        return {f"{i}.{k}": v for i, layer in enumerate(self.param_layers) for k, v in layer.params.items()}

    @property
    def grads(self) -> dict[str, np.ndarray]:
        return {f"{i}.{k}": v for i, layer in enumerate(self.param_layers) for k, v in layer.grads.items()}

    def forward(self, x: np.ndarray) -> np.ndarray:
        for layer in self.layers:
            x = layer.forward(x)
        return x

    def backward(self, dout: np.ndarray) -> np.ndarray:
        for layer in reversed(self.layers):
            dout = layer.backward(dout)
        return dout


def mlp(
    sizes: list[int], rng: np.random.Generator, activation: str = "tanh", final_act: bool = False, dtype=np.float64,
    input_grad: bool = True,
) -> Sequential:  # fmt: skip
    """Linear layers of ``sizes = [n_in, h1, ..., n_out]``, gain sqrt(2), with an activation after each
    one but the last (unless ``final_act``). x: (B, n_in) -> (B, n_out). ``input_grad=False``: backward
    computes no dx (the first layer's ``input_grad``) and returns None."""
    layers: list = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(Linear(n_in, n_out, np.sqrt(2.0), rng, dtype, input_grad=input_grad or i > 0))
        if final_act or i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return Sequential(layers)


NATURE_CONV = ((32, 8, 4), (64, 4, 2), (64, 3, 1))
"""(filters, kernel, stride) of the Nature-DQN torso (Mnih et al. 2015), also OpenAI baselines' A2C."""


def cnn(
    obs_shape: tuple[int, int, int], rng: np.random.Generator, conv: tuple[tuple[int, int, int], ...] = NATURE_CONV,
    hidden: tuple[int, ...] = (512,), dtype=np.float64, x_scale: float = 1.0 / 255.0,
) -> Sequential:  # fmt: skip
    """Conv layers (ReLU after each), flatten, dense ``hidden`` layers (ReLU), gain sqrt(2); the first scales x by
    ``x_scale`` (pixels in [0, 255], uint8, to [0, 1]).

    x: (B, H, W, C) -> (B, hidden[-1]); with the defaults (B, 84, 84, 4) -> (B, 512), the Nature torso.
    """
    (h, w, c), layers = obs_shape, []
    for filters, k, stride in conv:
        first = not layers  # no gradient is needed for the observations
        layers += [Conv2d(c, filters, k, stride, np.sqrt(2.0), rng, dtype, not first, x_scale if first else 1), ReLU()]
        c, h, w = filters, (h - k) // stride + 1, (w - k) // stride + 1
        if min(h, w) < 1:
            raise ValueError(f"observations of shape {obs_shape} are too small for the conv layers {conv}")
    layers.append(Flatten())
    return Sequential(layers + mlp([c * h * w, *hidden], rng, "relu", final_act=True, dtype=dtype).layers)


# ----------------------------------------------------------------------------------------------
# Action distributions. Each is built from the policy head's output for a batch of B states and
# gives sample / log_prob / entropy / mode, plus the gradients of log_prob and entropy with respect
# to the head's output (and, for the Gaussian, the log-std parameter).


def over_actions(op: np.ufunc, x: np.ndarray) -> np.ndarray:
    """The max or sum over the action axis: ``op.reduce(x, axis=1, keepdims=True)`` (op: np.maximum, np.add) bit for
    bit, x: (B, K) -> (B, 1). For K < 8 a loop over the columns, left to right as NumPy adds them, is faster than
    NumPy's reduction (480 x 2: 1 us against 18)."""
    if x.shape[1] >= 8:  # NumPy sums blocks of 8 pairwise
        return op.reduce(x, axis=1, keepdims=True)
    out = x[:, :1]
    for k in range(1, x.shape[1]):
        out = op(out, x[:, k : k + 1])
    return out


class Categorical:
    """pi(a|s) = softmax(logits) over ``K`` discrete actions; logits: (B, K), actions: (B,) ints."""

    def __init__(self, logits: np.ndarray):
        z = logits - over_actions(np.maximum, logits)  # stable log-softmax: logits - their max
        e = np.exp(z)
        total = over_actions(np.add, e)  # (B, 1)
        self.logp_all = z - np.log(total)  # (B, K)
        self.probs = e / total  # (B, K)
        self._entropy: np.ndarray | None = None

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One action per row, the inverse CDF at u ~ U(0, 1) from ``rng``: how many of the first K - 1 CDF values
        are below u (the last action takes the rest, whatever the rounding). -> (B,) int64."""
        u = rng.random((self.probs.shape[0], 1))
        cdf = np.add.accumulate(self.probs[:, :-1], axis=1)  # P(a <= k), k < K - 1: np.cumsum, faster
        return (cdf < u).sum(axis=1)

    def mode(self) -> np.ndarray:
        return self.probs.argmax(axis=1)

    def log_prob(self, actions: np.ndarray) -> np.ndarray:
        return self.logp_all[np.arange(len(actions)), actions]

    def entropy(self) -> np.ndarray:
        if self._entropy is None:  # -sum_k p_k log p_k, computed once: the loss and entropy_grad both use it
            self._entropy = -over_actions(np.add, self.probs * self.logp_all)[:, 0]
        return self._entropy

    def log_prob_grad(self, actions: np.ndarray) -> np.ndarray:
        """d log pi(a|s) / d logits = onehot(a) - p. -> (B, K)."""
        g = -self.probs
        g[np.arange(len(actions)), actions] += 1.0
        return g

    def entropy_grad(self) -> np.ndarray:
        """dH / d logits_k = -p_k (log p_k + H). -> (B, K)."""
        return -self.probs * (self.logp_all + self.entropy()[:, None])


class DiagGaussian:
    """pi(a|s) = N(mean, diag(exp(log_std))^2); mean: (B, D), log_std: (D,) shared by all states."""

    def __init__(self, mean: np.ndarray, log_std: np.ndarray):
        self.mean, self.log_std = mean, log_std
        self.std = np.exp(log_std)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return self.mean + self.std * rng.standard_normal(self.mean.shape)

    def mode(self) -> np.ndarray:
        return self.mean

    def log_prob(self, actions: np.ndarray) -> np.ndarray:
        z = (actions - self.mean) / self.std
        return -0.5 * (z * z).sum(axis=1) - self.log_std.sum() - 0.5 * self.mean.shape[1] * LOG_2PI

    def entropy(self) -> np.ndarray:
        h = self.log_std.sum() + 0.5 * self.mean.shape[1] * (1.0 + LOG_2PI)
        return np.full(self.mean.shape[0], h, dtype=self.mean.dtype)

    def log_prob_grad(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d log pi / d mean, d log pi / d log_std), both (B, D): ((a-mu)/s^2, ((a-mu)/s)^2 - 1)."""
        z = (actions - self.mean) / self.std
        return z / self.std, z * z - 1.0

    def entropy_grad(self) -> tuple[np.ndarray, np.ndarray]:
        """(dH / d mean, dH / d log_std), both (B, D): (0, 1)."""
        return np.zeros_like(self.mean), np.ones_like(self.mean)


# ----------------------------------------------------------------------------------------------


class ActorCritic:
    """Observations -> trunk(s) -> a policy head and a value head.

    The trunk is an MLP of ``hidden`` sizes for vector observations (``obs_shape`` an int), or for
    image observations (``obs_shape = (H, W, C)``, pixels in [0, 255]) the ``cnn`` torso scaled to
    [0, 1], then dense ``hidden`` layers. ``arch="shared"``: one trunk feeds both heads (A2C as the
    paper's Sec. II describes it, and baselines' Atari default); ``arch="separate"``: a policy trunk and
    a value trunk (the MLP default of Stable-Baselines3). The policy head gives logits
    (``action_kind="discrete"``) or the Gaussian mean (``"continuous"``, with a state-independent
    ``log_std`` parameter initialised to ``log_std_init``). Heads use orthogonal init with gain 0.01
    (policy) and 1.0 (value), hidden layers sqrt(2), as in baselines.

    obs: (B, obs_dim) or (B, H, W, C) -> head: (B, action_dim), values: (B,)
    """

    def __init__(
        self, obs_shape: int | tuple[int, int, int], action_kind: Literal["discrete", "continuous"], action_dim: int,
        rng: np.random.Generator, hidden: tuple[int, ...] = (64, 64), arch: Literal["shared", "separate"] = "separate",
        activation: str = "tanh", log_std_init: float = 0.0, dtype=np.float64,
        conv: tuple[tuple[int, int, int], ...] = NATURE_CONV,
    ):  # fmt: skip
        if arch not in ("shared", "separate"):
            raise ValueError(f"arch must be 'shared' or 'separate', got {arch!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.action_kind = action_kind
        self.arch = arch
        self.dtype = np.dtype(dtype)
        self.images = isinstance(obs_shape, tuple)
        feat = hidden[-1]

        def make_trunk() -> Sequential:
            if self.images:
                return cnn(obs_shape, rng, conv, hidden, dtype)
            return mlp([obs_shape, *hidden], rng, activation, final_act=True, dtype=dtype, input_grad=False)

        self.pi_trunk = make_trunk()
        self.v_trunk = self.pi_trunk if arch == "shared" else make_trunk()
        self.pi_head = Linear(feat, action_dim, 0.01, rng, dtype)
        self.v_head = Linear(feat, 1, 1.0, rng, dtype)

        param_layers = {"pi_head": self.pi_head, "v_head": self.v_head}  # by the parameters' name prefix
        trunks = {"trunk": self.pi_trunk} if arch == "shared" else {"pi_trunk": self.pi_trunk, "v_trunk": self.v_trunk}
        self.layers = [*(layer for trunk in trunks.values() for layer in trunk.layers), self.pi_head, self.v_head]
        for name, trunk in trunks.items():
            param_layers.update({f"{name}.{i}": layer for i, layer in enumerate(trunk.param_layers)})
        self.pack(param_layers, action_dim if action_kind == "continuous" else 0)
        if action_kind == "continuous":
            self.params["log_std"][...] = log_std_init

    def pack(self, layers: dict[str, Linear | Conv2d], n_log_std: int) -> None:
        """Put all parameters in one contiguous vector ``flat_params`` (gradients: ``flat_grads``).

        ``params`` and ``grads`` (keyed ``"<layer>.W"`` etc.) and the layers' own dicts become views
        into the two vectors, so RMSProp and clipping run as a few NumPy calls on two vectors instead
        of a few per parameter (bench.py: the optimizer's share of an update drops several-fold).
        """
        named = [(f"{name}.{k}", layer, k) for name, layer in layers.items() for k in layer.params]
        size = sum(layer.params[k].size for _, layer, k in named) + n_log_std
        self.flat_params = np.zeros(size, dtype=self.dtype)
        self.flat_grads = np.zeros(size, dtype=self.dtype)
        self.params, self.grads = {}, {}
        offset = 0
        for name, layer, k in named:
            shape, n = layer.params[k].shape, layer.params[k].size
            self.flat_params[offset : offset + n] = layer.params[k].ravel()
            layer.params[k] = self.params[name] = self.flat_params[offset : offset + n].reshape(shape)
            layer.grads[k] = self.grads[name] = self.flat_grads[offset : offset + n].reshape(shape)
            offset += n
        if n_log_std:
            self.params["log_std"] = self.flat_params[offset:]
            self.grads["log_std"] = self.flat_grads[offset:]

    def input(self, obs: np.ndarray) -> np.ndarray:
        """Observations in the network's dtype; image pixels as they are (``cnn``'s first layer scales them)."""
        return obs if self.images else np.asarray(obs, dtype=self.dtype)

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs: (B, *obs_shape) -> (policy head output (B, action_dim), values (B,)); keeps caches."""
        obs = self.input(obs)
        h_pi = self.pi_trunk.forward(obs)
        h_v = h_pi if self.arch == "shared" else self.v_trunk.forward(obs)
        return self.pi_head.forward(h_pi), self.v_head.forward(h_v)[:, 0]

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """The policy head alone, for acting: obs (B, *obs_shape) -> (B, action_dim). Overwrites the cache."""
        return self.pi_head.forward(self.pi_trunk.forward(self.input(obs)))

    def value(self, obs: np.ndarray) -> np.ndarray:
        """V(s) alone, for bootstrapping: obs (B, *obs_shape) -> (B,). Overwrites the forward cache."""
        return self.v_head.forward(self.v_trunk.forward(self.input(obs)))[:, 0]

    def caches(self) -> list[dict[str, np.ndarray]]:
        """What the last forward pass keeps for backward: each layer's arrays, batch (or batch x positions) first.
        A layer's other attributes do not depend on the batch."""
        return [{k: v for k, v in vars(layer).items() if isinstance(v, np.ndarray)} for layer in self.layers]

    def join_passes(self, passes: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
        """Reuse collect's T acting passes as the A2C loss's forward pass (a shared trunk: one CNN pass saved): the
        passes over the same N threads as one over their N T rows, thread by thread and step by step ((N, T) order,
        the learning batch's). Sets the caches, -> (head (N T, A), values (N T,)).

        passes: (head (N, A), values (N,), ``caches()``) of each step. The same as ``forward`` over those rows,
        without running it: bit for bit where the matrix products round a row alike at batch N and N T (it depends
        on the kernels and shapes: OpenBLAS's SkylakeX, the Nature CNN or an MLP, N a multiple of 4, as in every
        recorded run), else to rounding.
        """
        n = len(passes[0][1])

        def join(arrays: list[np.ndarray]) -> np.ndarray:  # T x (N ..., ...) -> (N T ..., ...)
            return np.stack([a.reshape(n, -1) for a in arrays], axis=1).reshape(-1, *arrays[0].shape[1:])

        for layer, *caches in zip(self.layers, *(step[2] for step in passes), strict=True):
            for name in list(caches[0]):  # popped: each step's arrays freed once joined, before the backward pass
                setattr(layer, name, join([cache.pop(name) for cache in caches]))
        return join([step[0] for step in passes]), join([step[1] for step in passes])

    def dist(self, head: np.ndarray) -> Categorical | DiagGaussian:
        """The action distribution for a policy-head output (B, action_dim)."""
        if self.action_kind == "discrete":
            return Categorical(head)
        return DiagGaussian(head, self.params["log_std"])

    def backward(self, d_head: np.ndarray, d_values: np.ndarray, d_log_std: np.ndarray | None = None):
        """Fill ``self.grads`` from dL/d(head output) (B, action_dim), dL/dV (B,), dL/d log_std (D,)."""
        d_h_pi = self.pi_head.backward(d_head)
        d_h_v = self.v_head.backward(d_values[:, None])
        if self.arch == "shared":
            self.pi_trunk.backward(d_h_pi + d_h_v)
        else:
            self.pi_trunk.backward(d_h_pi)
            self.v_trunk.backward(d_h_v)
        if d_log_std is not None:
            self.grads["log_std"][...] = d_log_std


@dataclass
class LossInfo:
    """The A2C loss of one batch, its parts (means over the batch) and the critic's explained variance."""

    loss: float
    policy_loss: float
    value_loss: float
    entropy: float
    explained_variance: float
    """1 - Var(R - V) / Var(R): how much of the returns' variance the critic explains (nan if Var(R) = 0)."""


def a2c_loss(
    model: ActorCritic, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray, advantages: np.ndarray | None = None,
    weights: np.ndarray | None = None, vf_coef: float = 0.5, ent_coef: float = 0.01,
    outputs: tuple[np.ndarray, np.ndarray] | None = None,
) -> LossInfo:  # fmt: skip
    """Algorithm 1's loss over a batch of B samples; fills ``model.grads`` with its gradient.

    L = -mean(w * A * log pi(a|s)) + vf_coef * mean((R - V(s))^2) - ent_coef * mean(H(pi(.|s)))

    Descending L follows Algorithm 1's two "Accumulate gradients" lines: the first term's gradient is
    -d theta / B, ``d theta = sum_i grad log pi(a_i|s_i) (R_i - V(s_i))``, the second's vf_coef / B times
    ``sum_i d (R_i - V(s_i))^2 / d theta_v``; the third is A3C/A2C's entropy bonus. The advantage ``A`` is a
    constant: when ``advantages`` is None it is ``R - V(s)`` from this forward pass, with no gradient
    through it. ``weights`` (B,) default to 1 (on-policy); V-trace passes truncated importance weights.

    obs: (B, *obs_shape), actions: (B,) or (B, D), returns / advantages / weights: (B,). ``outputs``: the (head,
    values) of a forward pass over obs already made, its caches in place (``ActorCritic.join_passes``).
    """
    cast = model.dtype.type
    returns = returns.astype(cast, copy=False)  # compute in the model's dtype (float32 is faster)
    advantages = None if advantages is None else advantages.astype(cast, copy=False)
    weights = None if weights is None else weights.astype(cast, copy=False)
    if model.action_kind == "continuous":
        actions = actions.astype(cast, copy=False)
    head, values = model.forward(obs) if outputs is None else outputs
    dist = model.dist(head)
    err = returns - values  # (B,) R - V(s)
    advantages = err if advantages is None else advantages  # A2C's advantage: R - V(s)
    w_adv = advantages if weights is None else weights * advantages
    logp = dist.log_prob(actions)
    entropy = dist.entropy()
    policy_loss = -mean(w_adv * logp)
    value_loss = mean(err * err)
    mean_entropy = mean(entropy)
    loss = policy_loss + vf_coef * value_loss - ent_coef * mean_entropy

    n = len(returns)
    d_logp = -w_adv / n  # dL / d log pi, (B,)
    d_values = -2.0 * vf_coef * err / n  # dL / dV, (B,)
    d_ent = -ent_coef / n  # dL / dH, scalar
    g_logp, g_ent = dist.log_prob_grad(actions), dist.entropy_grad()
    if model.action_kind == "discrete":
        model.backward(d_logp[:, None] * g_logp + d_ent * g_ent, d_values)
    else:
        d_mean = d_logp[:, None] * g_logp[0] + d_ent * g_ent[0]
        d_log_std = (d_logp[:, None] * g_logp[1] + d_ent * g_ent[1]).sum(axis=0)
        model.backward(d_mean, d_values, d_log_std)
    var_returns = mean(np.square(returns - mean(returns)))  # np.var(returns), bit for bit
    explained = 1.0 - mean(np.square(err - mean(err))) / var_returns if var_returns > 0 else np.nan
    return LossInfo(float(loss), float(policy_loss), float(value_loss), float(mean_entropy), float(explained))


def mean(x: np.ndarray) -> np.floating:
    """``np.mean(x)`` of a 1-D array bit for bit, without its 5 us Python layer: sum / count in float64, as x.dtype."""
    total = np.add.reduce(x)
    return total.dtype.type(total / np.intp(len(x)))


def clip_grad_norm(grads: dict[str, np.ndarray], max_norm: float) -> float:
    """Scale all gradients together so their global L2 norm is at most ``max_norm``; in place.

    As ``torch.nn.utils.clip_grad_norm_``: the scale is ``max_norm / (norm + 1e-6)`` when below 1.
    Returns the norm before clipping.
    """
    norm = float(np.sqrt(sum(float(np.vdot(g, g)) for g in grads.values())))
    scale = max_norm / (norm + 1e-6)
    if scale < 1.0:
        for g in grads.values():
            g *= scale
    return norm


class RMSProp:
    """RMSProp exactly as ``torch.optim.RMSprop`` computes it (not centered, no momentum):

        v     <- alpha * v + (1 - alpha) * g^2
        theta <- theta - lr * g / (sqrt(v) + eps)

    with ``v`` starting at 0. TensorFlow's RMSProp (used by the original OpenAI baselines A2C) puts eps
    inside the square root, ``theta <- theta - lr * g / sqrt(v + eps)``, and starts ``v`` at 1, which
    makes the first steps much smaller; ``tf_like=True`` computes that (as Stable-Baselines3's
    RMSpropTFLike, which the RL Zoo uses for Atari). Defaults lr 7e-4, alpha 0.99, eps 1e-5 are the A2C
    ones of OpenAI baselines and Stable-Baselines3.
    """

    def __init__(
        self, params: dict[str, np.ndarray], lr: float = 7e-4, alpha: float = 0.99, eps: float = 1e-5,
        tf_like: bool = False,
    ):  # fmt: skip
        self.params = params
        self.lr, self.alpha, self.eps, self.tf_like = lr, alpha, eps, tf_like
        self.state = {k: (np.ones_like(p) if tf_like else np.zeros_like(p)) for k, p in params.items()}

    def step(self, grads: dict[str, np.ndarray]) -> None:
        for k, p in self.params.items():
            g, v = grads[k], self.state[k]
            v *= self.alpha
            v += (1.0 - self.alpha) * g * g
            denominator = np.sqrt(v + self.eps) if self.tf_like else np.sqrt(v) + self.eps
            p -= self.lr * g / denominator
