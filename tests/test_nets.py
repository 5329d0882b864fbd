"""nets.py: every backward pass against finite differences (float64), RMSProp, clipping; runs.py's checkpoints."""

import pathlib
import re
import threading
import time
import types

import numpy as np
import pytest
from fdcheck import assert_close, numeric_grad

import nets
import runs  # the checkpoint of a network and its optimizer

LAYER_TOL = 1e-7
LOSS_TOL = 1e-6
SEEDS = [0, 1, 2]


def random_shape(rng):
    return int(rng.integers(1, 7)), int(rng.integers(1, 9)), int(rng.integers(1, 9))


def check_layer(layer, x, rng, what, input_grad=True):
    """Check dx (unless the layer skips it) and every parameter gradient on the scalar ``sum(out * G)``."""
    out = layer.forward(x)
    g_out = rng.standard_normal(out.shape)
    dx = layer.backward(g_out)

    def f():
        return float(np.sum(layer.forward(x) * g_out))

    if input_grad:
        assert_close(dx, numeric_grad(f, x), LAYER_TOL, f"{what} dx")
    else:
        assert dx is None
    for k, p in layer.params.items():
        layer.forward(x)
        layer.backward(g_out)
        analytic = layer.grads[k].copy()
        assert_close(analytic, numeric_grad(f, p), LAYER_TOL, f"{what} d{k}")


@pytest.mark.parametrize("seed", SEEDS)
def test_linear_gradients(seed):
    rng = np.random.default_rng(seed)
    b, n_in, n_out = random_shape(rng)
    check_layer(nets.Linear(n_in, n_out, 1.3, rng), rng.standard_normal((b, n_in)), rng, "Linear")


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("act", ["tanh", "relu"])
def test_activation_gradients(seed, act):
    rng = np.random.default_rng(seed)
    b, n, _ = random_shape(rng)
    x = rng.standard_normal((b, n))
    x[np.abs(x) < 1e-3] = 0.5  # keep ReLU's kink out of the finite-difference stencil
    check_layer(nets.ACTIVATIONS[act](), x, rng, act)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("act", ["tanh", "relu"])
def test_mlp_gradients(seed, act):
    rng = np.random.default_rng(seed)
    b, n_in, n_out = random_shape(rng)
    sizes = [n_in, int(rng.integers(2, 8)), int(rng.integers(2, 8)), n_out]
    net = nets.mlp(sizes, rng, act)
    for k, p in net.params.items():
        if k.endswith(".b"):  # non-zero biases, so a row that ReLU zeroes does not sit on the next kink
            p += rng.standard_normal(p.shape)
    check_layer(net, rng.standard_normal((b, n_in)), rng, f"MLP {sizes}")


def check_loss_gradients(model, obs, actions, returns, adv, weights, what):
    """Every parameter gradient of the weighted A2C loss against finite differences (tolerance LOSS_TOL)."""
    kw = dict(advantages=adv, weights=weights, vf_coef=0.7, ent_coef=0.05)
    nets.a2c_loss(model, obs, actions, returns, **kw)
    analytic = {k: g.copy() for k, g in model.grads.items()}
    for k, p in model.params.items():
        numeric = numeric_grad(lambda: nets.a2c_loss(model, obs, actions, returns, **kw).loss, p)
        assert_close(analytic[k], numeric, LOSS_TOL, f"{what} loss d{k}")


def naive_conv(x, w, b, stride):
    """The definition, loop by loop: out[n, i, j, f] = b[f] + sum_{p,q,c} x[n, i s + p, j s + q, c] w[p, q, c, f]."""
    n, h, wd, _ = x.shape
    k, _, _, f = w.shape
    ho, wo = (h - k) // stride + 1, (wd - k) // stride + 1
    out = np.zeros((n, ho, wo, f))
    for i in range(ho):
        for j in range(wo):
            patch = x[:, i * stride : i * stride + k, j * stride : j * stride + k, :]  # (n, k, k, c)
            out[:, i, j] = np.tensordot(patch, w, axes=([1, 2, 3], [0, 1, 2])) + b
    return out


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("k, stride", [(3, 1), (4, 2), (8, 4), (2, 2), (3, 2)])
def test_conv2d_forward_and_gradients(seed, k, stride):
    rng = np.random.default_rng(seed)
    c_in, c_out = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    h, w = k + stride * int(rng.integers(0, 3)) + int(rng.integers(0, stride)), k + stride * int(rng.integers(0, 3))
    layer = nets.Conv2d(c_in, c_out, k, stride, 1.0, rng)
    layer.params["b"][...] = rng.standard_normal(c_out)
    x = rng.standard_normal((int(rng.integers(1, 4)), h, w, c_in))
    reference = naive_conv(x, layer.params["W"], layer.params["b"], stride)
    np.testing.assert_allclose(layer.forward(x), reference, rtol=1e-12, atol=1e-12)
    check_layer(layer, x, rng, f"Conv2d k{k} s{stride} x{x.shape}")


def test_conv2d_scales_its_input_in_forward_and_gradients():
    """x_scale (cnn's first layer: pixels to [0, 1]) multiplies x, so dx is scaled too (a layer that needs dx)."""
    rng = np.random.default_rng(4)
    layer = nets.Conv2d(2, 3, 4, 2, 1.0, rng, x_scale=0.37)
    layer.params["b"][...] = rng.standard_normal(3)
    x = rng.standard_normal((3, 9, 8, 2))
    reference = naive_conv(0.37 * x, layer.params["W"], layer.params["b"], 2)
    np.testing.assert_allclose(layer.forward(x), reference, rtol=1e-12, atol=1e-12)
    check_layer(layer, x, rng, "Conv2d with x_scale 0.37")


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_image_pixels_enter_the_network_as_converted_then_scaled_bit_for_bit(dtype):
    """cnn's first layer scales the uint8 pixels as it copies them into its im2col matrix, in one pass; the recorded
    runs converted them first, then multiplied (ActorCritic.input did), then copied: the same bits. A scale computed
    in float64 and rounded after would change 126 of the 256 values in float32."""
    pixels = np.arange(256, dtype=np.uint8).reshape(4, 4, 4, 4)  # every value, as (B, H, W, C)
    first = nets.cnn((4, 4, 4), np.random.default_rng(0), conv=((3, 2, 1), (2, 2, 1)), hidden=(2,), dtype=dtype)
    assert [layer.x_scale for layer in first.layers if isinstance(layer, nets.Conv2d)] == [dtype(1.0 / 255.0), 1]
    scaled = first.layers[0]
    plain = nets.Conv2d(4, 3, 2, 1, 1.0, np.random.default_rng(0), dtype)
    plain.params["W"][...] = scaled.params["W"]
    out, reference = scaled.forward(pixels), plain.forward(pixels.astype(dtype) * dtype(1.0 / 255.0))
    assert nets.ActorCritic.input(types.SimpleNamespace(images=True), pixels) is pixels  # uint8 to the first layer
    assert scaled.cols.tobytes() == plain.cols.tobytes() and out.tobytes() == reference.tobytes()


def test_conv2d_input_gradient_over_more_observations_than_one_col2im_block():
    """col2im adds 16 observations at a time: 35 are two whole blocks and a part, with overlapping windows."""
    rng = np.random.default_rng(3)
    layer = nets.Conv2d(2, 3, 3, 2, 1.0, rng)
    check_layer(layer, rng.standard_normal((35, 7, 7, 2)), rng, "Conv2d k3 s2 over 35 observations")


@pytest.mark.parametrize("threads", [2, 3])
@pytest.mark.parametrize("batch", [64, 67, 100])  # parts of 32-34 observations: two col2im blocks and a part each
def test_conv2d_copies_in_threads_give_the_bits_of_one(monkeypatch, threads, batch):
    """over_batch: im2col and col2im on parts of the batch at once are the one-thread computation bit for bit. Bugs
    caught: parts that overlap (windows added twice by col2im), a part left out, a part not waited for."""
    rng = np.random.default_rng(6)
    layer = nets.Conv2d(3, 4, 4, 2, 1.0, rng, np.float32)
    x, results = rng.standard_normal((batch, 12, 10, 3)).astype(np.float32), []
    dout = rng.standard_normal((batch, 5, 4, 4)).astype(np.float32)
    for count in (1, threads):
        monkeypatch.setattr(nets, "COPY_THREADS", count)
        out, dx = layer.forward(x), layer.backward(dout)
        results.append([out, dx, layer.cols, layer.grads["W"].copy()])
    for one, several in zip(*results, strict=True):
        assert one.tobytes() == several.tobytes()


def test_over_batch_parts_and_errors(monkeypatch):
    """Parts of 32 observations at least, one in this thread; every part done before an error is raised, the first
    failing part's (this thread's, else in order); no thread left once a call returns (a forked env worker would
    inherit none)."""
    monkeypatch.setattr(nets, "COPY_THREADS", 3)
    done, threads = [], set()

    def part(rows: slice, failing: tuple[int, ...] = ()) -> None:
        threads.add(threading.current_thread().name)
        if rows.start in failing:
            raise ValueError(f"part {rows.start}")
        time.sleep(0.05)
        done.append((rows.start, rows.stop))

    for batch, parts in ((63, [(0, 63)]), (64, [(0, 32), (32, 64)]), (100, [(0, 33), (33, 66), (66, 100)])):
        done.clear()
        threads.clear()
        nets.over_batch(part, batch)
        assert sorted(done) == parts and len(threads) == len(parts)
    for failing, raised, rest in (((0,), 0, [(33, 66), (66, 100)]), ((33,), 33, [(0, 33), (66, 100)]),
                                  ((0, 66), 0, [(33, 66)]), ((33, 66), 33, [(0, 33)])):  # fmt: skip
        done.clear()
        with pytest.raises(ValueError, match=f"part {raised}"):
            nets.over_batch(lambda rows: part(rows, failing), 100)  # noqa: B023
        assert sorted(done) == rest
    assert not [t for t in threading.enumerate() if t.name.startswith("nets-copy")]


def test_flatten_and_cnn_gradients():
    rng = np.random.default_rng(0)
    net = nets.cnn((11, 9, 2), rng, conv=((3, 3, 2), (4, 2, 1)), hidden=(5,))
    for k, p in net.params.items():
        if k.endswith(".b"):
            p += rng.standard_normal(p.shape)  # keep pre-activations off ReLU's kink
    check_layer(net, rng.uniform(0, 255, (2, 11, 9, 2)), rng, "CNN", input_grad=False)  # pixels; they need no dx


def test_nature_cnn_shapes():
    net = nets.cnn((84, 84, 4), np.random.default_rng(0), dtype=np.float32)
    assert [p.shape for p in net.params.values()] == [
        (8, 8, 4, 32), (32,), (4, 4, 32, 64), (64,), (3, 3, 64, 64), (64,), (3136, 512), (512,)
    ]  # fmt: skip
    assert net.forward(np.zeros((2, 84, 84, 4), np.float32)).shape == (2, 512)
    with pytest.raises(ValueError, match="too small"):
        nets.cnn((20, 20, 4), np.random.default_rng(0))


@pytest.mark.parametrize("arch", ["shared", "separate"])
def test_cnn_actor_critic_loss_gradients(arch):
    rng = np.random.default_rng(1)
    model = nets.ActorCritic((10, 10, 2), "discrete", 3, rng, hidden=(6,), arch=arch, conv=((3, 4, 2), (4, 2, 2)))
    for p in model.params.values():
        p += 0.3 * rng.standard_normal(p.shape)
    obs = rng.integers(0, 256, (4, 10, 10, 2)).astype(np.uint8)  # pixels, scaled to [0, 1] inside
    actions, returns, adv, weights = (
        rng.integers(0, 3, 4),
        rng.standard_normal(4),
        rng.standard_normal(4),
        rng.uniform(0.2, 2, 4),
    )
    check_loss_gradients(model, obs, actions, returns, adv, weights, f"CNN {arch}")


def layer_state(layer) -> list[tuple[str, object]]:
    """A layer's attributes but its parameters and gradients (its cache and settings), copied, by name."""
    return [(k, np.copy(v)) for k, v in sorted(vars(layer).items()) if k not in ("params", "grads")]


@pytest.mark.parametrize("images", [True, False])
@pytest.mark.parametrize("arch", ["shared", "separate"])
def test_joined_acting_passes_are_the_forward_pass_over_their_rows(images, arch):
    """join_passes: T passes over N threads, joined, are the pass over the N T rows in the learning batch's (N, T)
    order: outputs, every layer's cache and so the gradients. Bugs caught: rows joined step by step ((T, N)), a
    layer's cache left from the last pass, a cache whose batch size is kept outside the arrays (Conv2d's input
    shape, Flatten's) so that backward shapes dx for one step."""
    rng = np.random.default_rng(4)
    n, t, shape = 3, 4, ((10, 10, 2) if images else 5)
    model = nets.ActorCritic(shape, "discrete", 3, rng, hidden=(6,), arch=arch, conv=((3, 4, 2), (4, 2, 2)))
    for p in model.params.values():  # larger heads than the 0.01 init, so every row differs
        p += 0.3 * rng.standard_normal(p.shape)
    obs = rng.integers(0, 256, (n, t, *np.atleast_1d(shape))).astype(np.uint8 if images else np.float64)  # (N, T, ...)
    passes = [(*model.forward(obs[:, i]), model.caches()) for i in range(t)]
    model.value(obs[:, 0])  # collect's V(s_T) pass: other caches, which the join replaces
    head, values = model.join_passes(passes)
    model.backward(d_head := rng.standard_normal(head.shape), d_values := rng.standard_normal(len(values)))
    joined, grads = [layer_state(layer) for layer in model.layers], model.flat_grads.copy()

    fresh_head, fresh_values = model.forward(obs.reshape(n * t, *obs.shape[2:]))  # (N T, ...)
    model.backward(d_head, d_values)
    np.testing.assert_allclose(head, fresh_head, rtol=1e-12)
    np.testing.assert_allclose(values, fresh_values, rtol=1e-12)
    for layer, cache in zip(model.layers, joined, strict=True):
        fresh = layer_state(layer)
        assert [k for k, _ in cache] == [k for k, _ in fresh], type(layer).__name__
        for (k, a), (_, b) in zip(cache, fresh, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, err_msg=f"{type(layer).__name__}.{k}")
    np.testing.assert_allclose(grads, model.flat_grads, rtol=1e-10, atol=1e-14)
    assert np.abs(grads).max() > 0.1


@pytest.mark.skipif(runs.blas_core() != "SkylakeX", reason="the recorded runs' BLAS kernels")
@pytest.mark.parametrize("images", [True, False])
@pytest.mark.parametrize("blas_threads", ["1", "2"])  # 2: Atari's default (a2cer.build)
def test_joined_passes_are_a_second_pass_bit_for_bit_with_the_recorded_runs_kernels(images, blas_threads):
    """With OpenBLAS's SkylakeX kernels, float32 and 16 envs (the recorded runs'), the join gives the bits of a
    second pass: reusing the passes left those runs as they were. Fails where the products round a row otherwise
    at 16 and 80 rows (another OpenBLAS, other kernels), where the recorded runs would no longer repeat."""
    runs.use_blas_threads(blas_threads)  # the next test has a2cer's count again (conftest)
    assert runs.blas_function("openblas_get_num_threads")() == int(blas_threads)
    rng = np.random.default_rng(5)
    n, t, shape = 16, 5, ((84, 84, 4) if images else 4)  # the Pong and CartPole networks (the rounding is the shapes')
    model = nets.ActorCritic(shape, "discrete", 6, rng, hidden=(512,) if images else (64, 64), arch="shared",
                             activation="relu" if images else "tanh", dtype=np.float32)  # fmt: skip
    obs = rng.integers(0, 256, (n, t, *np.atleast_1d(shape))).astype(np.uint8 if images else np.float32)
    passes = [(*model.forward(obs[:, i]), model.caches()) for i in range(t)]
    head, values = model.join_passes(passes)
    model.backward(head, values)
    grads = model.flat_grads.copy()
    fresh_head, fresh_values = model.forward(obs.reshape(n * t, *obs.shape[2:]))
    model.backward(fresh_head, fresh_values)
    for joined, fresh in ((head, fresh_head), (values, fresh_values), (grads, model.flat_grads)):
        assert joined.dtype == fresh.dtype == np.float32
        np.testing.assert_array_equal(joined, fresh)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("k", [2, 5, 9, 18])  # 9, 18: BeamRider's and the full Atari action sets (op.reduce)
def test_categorical_gradients(seed, k):
    rng = np.random.default_rng(seed)
    b = int(rng.integers(1, 7))
    logits = 2.0 * rng.standard_normal((b, k))
    actions = rng.integers(0, k, b)
    c = rng.standard_normal(b)  # weights so that every row's gradient is checked
    d = nets.Categorical(logits)
    np.testing.assert_allclose(d.probs.sum(axis=1), 1.0)
    g_logp = c[:, None] * d.log_prob_grad(actions)
    g_ent = c[:, None] * d.entropy_grad()
    assert_close(
        g_logp, numeric_grad(lambda: float(c @ nets.Categorical(logits).log_prob(actions)), logits), LAYER_TOL, "logp"
    )
    assert_close(g_ent, numeric_grad(lambda: float(c @ nets.Categorical(logits).entropy()), logits), LAYER_TOL, "H")


@pytest.mark.parametrize("p", [[0.1, 0.6, 0.3], [0.02, 0.2, 0.05, 0.13, 0.01, 0.3, 0.04, 0.15, 0.1]])
def test_categorical_is_stable_and_samples_its_probabilities(p):
    d = nets.Categorical(np.array([[1000.0, 0.0, -1000.0], [0.0, np.log(3.0), 0.0]]))
    assert np.all(np.isfinite(d.logp_all[0, :2]))
    np.testing.assert_allclose(d.probs[1], [0.2, 0.6, 0.2])
    assert list(d.mode()) == [0, 1]
    # asymmetric probabilities (a mirrored or shifted sampler would miss them), 3 and 9 actions
    big = nets.Categorical(np.tile(np.log(p) + 1.7, (40000, 1)))
    np.testing.assert_allclose(big.probs[0], p, rtol=1e-12)
    freq = np.bincount(big.sample(np.random.default_rng(0)), minlength=len(p)) / 40000
    np.testing.assert_allclose(freq, p, atol=5 * np.sqrt(0.25 / 40000))  # 5 standard errors at most


def test_over_actions_is_numpys_reduction_bit_for_bit():
    rng = np.random.default_rng(4)
    for k in range(1, 21):  # the column loop below 8 columns, NumPy's reduction from 8 on
        for b in (1, k, 7):
            x = rng.standard_normal((b, k)) * 10.0 ** rng.integers(-3, 4, (b, k))
            for op in (np.maximum, np.add):
                np.testing.assert_array_equal(nets.over_actions(op, x), op.reduce(x, axis=1, keepdims=True))


def test_gaussian_samples_have_the_policys_mean_and_standard_deviation():
    mean, log_std = np.array([[0.5, -2.0, 0.0]]), np.array([-1.0, 0.3, 1.2])
    d = nets.DiagGaussian(np.tile(mean, (40000, 1)), log_std)
    a = d.sample(np.random.default_rng(5))  # (40000, 3)
    std = np.exp(log_std)
    assert (np.abs(a.mean(axis=0) - mean[0]) < 5 * std / np.sqrt(40000)).all()  # 5 standard errors
    np.testing.assert_allclose(a.std(axis=0), std, rtol=5 / np.sqrt(2 * 40000))


@pytest.mark.parametrize("seed", SEEDS)
def test_gaussian_gradients(seed):
    rng = np.random.default_rng(seed)
    b, dim = int(rng.integers(1, 7)), int(rng.integers(1, 5))
    mean, log_std = rng.standard_normal((b, dim)), 0.5 * rng.standard_normal(dim)
    actions = mean + np.exp(log_std) * rng.standard_normal((b, dim))
    c = rng.standard_normal(b)
    d = nets.DiagGaussian(mean, log_std)
    (gm, gs), (hm, hs) = d.log_prob_grad(actions), d.entropy_grad()

    def logp():
        return float(c @ nets.DiagGaussian(mean, log_std).log_prob(actions))

    def ent():
        return float(c @ nets.DiagGaussian(mean, log_std).entropy())

    assert_close(c[:, None] * gm, numeric_grad(logp, mean), LAYER_TOL, "logp d mean")
    assert_close(c @ gs, numeric_grad(logp, log_std), LAYER_TOL, "logp d log_std")
    assert_close(c[:, None] * hm, numeric_grad(ent, mean), LAYER_TOL, "H d mean")
    assert_close(c @ hs, numeric_grad(ent, log_std), LAYER_TOL, "H d log_std")


def test_gaussian_log_prob_matches_the_density():
    mean, log_std, a = np.array([[0.5, -1.0]]), np.array([0.2, -0.3]), np.array([[1.0, 0.0]])
    s = np.exp(log_std)
    density = np.prod(np.exp(-0.5 * ((a - mean) / s) ** 2) / (s * np.sqrt(2 * np.pi)))
    np.testing.assert_allclose(nets.DiagGaussian(mean, log_std).log_prob(a), np.log(density))
    np.testing.assert_allclose(
        nets.DiagGaussian(mean, log_std).entropy(), np.sum(0.5 * np.log(2 * np.pi * np.e * s**2))
    )


def make_batch(rng, kind, obs_dim, action_dim, b):
    obs = rng.standard_normal((b, obs_dim))
    if kind == "discrete":
        actions = rng.integers(0, action_dim, b)
    else:
        actions = rng.standard_normal((b, action_dim))
    return obs, actions, rng.standard_normal(b), rng.standard_normal(b), rng.uniform(0.2, 2.0, b)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("arch", ["shared", "separate"])
@pytest.mark.parametrize("kind", ["discrete", "continuous"])
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_a2c_loss_gradients(seed, arch, kind, activation):
    rng = np.random.default_rng(seed)
    obs_dim, action_dim, b = int(rng.integers(1, 6)), int(rng.integers(2, 5)), int(rng.integers(2, 8))
    model = nets.ActorCritic(
        obs_dim, kind, action_dim, rng, hidden=(5, 4), arch=arch, activation=activation, log_std_init=0.3
    )
    for p in model.params.values():  # larger heads than the 0.01 init, so every term matters
        p += 0.3 * rng.standard_normal(p.shape)
    obs, actions, returns, adv, weights = make_batch(rng, kind, obs_dim, action_dim, b)
    check_loss_gradients(model, obs, actions, returns, adv, weights, f"{arch}/{kind}/{activation}")


def test_a2c_loss_parts_and_default_advantage():
    rng = np.random.default_rng(3)
    model = nets.ActorCritic(3, "discrete", 2, rng, arch="shared")
    obs, actions, returns, _, _ = make_batch(rng, "discrete", 3, 2, 6)
    info = nets.a2c_loss(model, obs, actions, returns, vf_coef=0.5, ent_coef=0.01)
    grads_default = {k: g.copy() for k, g in model.grads.items()}
    head, values = model.forward(obs)
    d = model.dist(head)
    assert info.policy_loss == pytest.approx(-np.mean((returns - values) * d.log_prob(actions)))
    assert info.value_loss == pytest.approx(np.mean((returns - values) ** 2))
    assert info.entropy == pytest.approx(np.mean(d.entropy()))
    assert info.loss == pytest.approx(info.policy_loss + 0.5 * info.value_loss - 0.01 * info.entropy)
    nets.a2c_loss(model, obs, actions, returns, advantages=returns - values, vf_coef=0.5, ent_coef=0.01)
    for k, g in model.grads.items():
        np.testing.assert_array_equal(g, grads_default[k], err_msg=k)


def test_importance_weights_scale_the_policy_term_only():
    rng = np.random.default_rng(6)
    model = nets.ActorCritic(3, "discrete", 4, rng, arch="separate", dtype=np.float64)
    obs, actions, returns, adv, weights = make_batch(rng, "discrete", 3, 4, 9)
    plain = nets.a2c_loss(model, obs, actions, returns, advantages=adv, vf_coef=0.5, ent_coef=0.01)
    plain_grads = {k: g.copy() for k, g in model.grads.items()}
    weighted = nets.a2c_loss(model, obs, actions, returns, advantages=adv, weights=weights, vf_coef=0.5, ent_coef=0.01)
    assert weighted.value_loss == plain.value_loss and weighted.entropy == plain.entropy
    for k, g in model.grads.items():
        if k.startswith("v_"):  # the critic's trunk and head: its loss carries no weights
            np.testing.assert_array_equal(g, plain_grads[k], err_msg=k)
    logp = nets.Categorical(model.forward(obs)[0]).log_prob(actions)
    assert weighted.policy_loss == pytest.approx(-np.mean(weights * adv * logp), rel=1e-12)
    assert weighted.policy_loss != pytest.approx(plain.policy_loss)


@pytest.mark.parametrize("term", ["policy", "value", "entropy"])
def test_a_small_step_down_the_loss_improves_each_term_as_intended(term):
    # Independent of the loss formula: a gradient step on the policy term alone (A > 0) makes the actions
    # taken more likely, on the value term alone brings V(s) towards R, on the entropy bonus alone raises H.
    rng = np.random.default_rng(7)
    model = nets.ActorCritic(3, "discrete", 4, rng, arch="shared", dtype=np.float64)
    for p in model.params.values():
        p += 0.3 * rng.standard_normal(p.shape)
    obs, actions, returns, _, _ = make_batch(rng, "discrete", 3, 4, 16)
    adv = np.full(16, 1.0) if term == "policy" else np.zeros(16)
    coefs = {"policy": (0.0, 0.0), "value": (1.0, 0.0), "entropy": (0.0, 1.0)}[term]

    def measure():
        head, values = model.forward(obs)
        d = model.dist(head)
        return {
            "policy": d.log_prob(actions).mean(),
            "value": -np.mean((returns - values) ** 2),
            "entropy": d.entropy().mean(),
        }[term]

    before = measure()
    nets.a2c_loss(model, obs, actions, returns, advantages=adv, vf_coef=coefs[0], ent_coef=coefs[1])
    model.flat_params -= 1e-3 * model.flat_grads
    assert measure() > before


def test_rmsprop_matches_the_formula_over_several_steps():
    rng = np.random.default_rng(0)
    params = {"a": rng.standard_normal((3, 2)), "b": rng.standard_normal(4)}
    expected = {k: v.copy() for k, v in params.items()}
    v_ref = {k: np.zeros_like(v) for k, v in params.items()}
    opt = nets.RMSProp(params, lr=0.01, alpha=0.9, eps=1e-5)
    for _ in range(5):
        grads = {k: rng.standard_normal(v.shape) for k, v in params.items()}
        opt.step(grads)
        for k in params:
            v_ref[k] = 0.9 * v_ref[k] + 0.1 * grads[k] ** 2
            expected[k] = expected[k] - 0.01 * grads[k] / (np.sqrt(v_ref[k]) + 1e-5)
    for k in params:
        np.testing.assert_allclose(params[k], expected[k], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(opt.state[k], v_ref[k], rtol=1e-12)


def test_tf_like_rmsprop_matches_its_formula():
    rng = np.random.default_rng(1)
    params = {"a": rng.standard_normal(5)}
    expected, v_ref = params["a"].copy(), np.ones(5)  # TensorFlow starts the average at 1
    opt = nets.RMSProp(params, lr=0.01, alpha=0.9, eps=1e-5, tf_like=True)
    for _ in range(4):
        g = rng.standard_normal(5)
        opt.step({"a": g})
        v_ref = 0.9 * v_ref + 0.1 * g**2
        expected = expected - 0.01 * g / np.sqrt(v_ref + 1e-5)  # eps inside the square root
    np.testing.assert_allclose(params["a"], expected, rtol=1e-12)


@pytest.mark.parametrize("tf_like", [False, True])
def test_rmsprop_against_its_closed_form_for_a_constant_gradient(tf_like):
    # Not the recursion again: for a constant gradient g the average after s steps is v_s = a^s v_0 + (1 - a^s) g^2
    # (v_0 = 0 in PyTorch's form, 1 in TensorFlow's), so theta moves by lr g / (sqrt(v_s) + eps) or
    # lr g / sqrt(v_s + eps) at step s. A swapped alpha and 1 - alpha, or eps on the wrong side, fails this.
    g, lr, a, eps, steps = np.array([0.3, -2.0, 5.0]), 0.01, 0.9, 1e-5, 6
    params = {"w": np.zeros(3)}
    opt = nets.RMSProp(params, lr=lr, alpha=a, eps=eps, tf_like=tf_like)
    for _ in range(steps):
        opt.step({"w": g.copy()})
    v0 = 1.0 if tf_like else 0.0
    v = [a**s * v0 + (1 - a**s) * g**2 for s in range(1, steps + 1)]
    moves = [lr * g / (np.sqrt(vs + eps) if tf_like else np.sqrt(vs) + eps) for vs in v]
    np.testing.assert_allclose(params["w"], -np.sum(moves, axis=0), rtol=1e-12)
    np.testing.assert_allclose(opt.state["w"], v[-1], rtol=1e-12)
    if not tf_like:  # PyTorch's first step: lr g / (sqrt(1 - alpha) |g| + eps), about lr sign(g) / sqrt(0.1)
        assert abs(moves[0][2]) == pytest.approx(lr / np.sqrt(1 - a), rel=1e-5)


def test_clip_grad_norm():
    rng = np.random.default_rng(0)
    grads = {"a": rng.standard_normal((4, 4)), "b": rng.standard_normal(3)}
    total = np.sqrt(sum(np.sum(g**2) for g in grads.values()))
    assert nets.clip_grad_norm(grads, 0.5) == pytest.approx(total)
    after = np.sqrt(sum(np.sum(g**2) for g in grads.values()))
    assert after == pytest.approx(0.5, rel=1e-5)
    small = {k: g * 0.1 / after for k, g in grads.items()}
    before = {k: g.copy() for k, g in small.items()}
    nets.clip_grad_norm(small, 0.5)
    for k in small:
        np.testing.assert_array_equal(small[k], before[k])


def test_orthogonal_init_and_head_gains():
    rng = np.random.default_rng(0)
    w = nets.orthogonal((8, 3), 2.0, rng)
    np.testing.assert_allclose(w.T @ w, 4.0 * np.eye(3), atol=1e-12)
    model = nets.ActorCritic(8, "discrete", 3, rng)
    pi = model.params["pi_head.W"]
    np.testing.assert_allclose(pi.T @ pi, 1e-4 * np.eye(3), atol=1e-12)
    assert not model.params["pi_head.b"].any()


@pytest.mark.parametrize("arch", ["shared", "separate"])
def test_parameters_and_gradients_are_views_of_one_vector(arch):
    rng = np.random.default_rng(0)
    model = nets.ActorCritic(3, "continuous", 2, rng, arch=arch, log_std_init=-0.5)
    assert model.flat_params.size == sum(p.size for p in model.params.values())
    for k in model.params:
        assert np.shares_memory(model.params[k], model.flat_params), k
        assert np.shares_memory(model.grads[k], model.flat_grads), k
    np.testing.assert_array_equal(model.params["log_std"], [-0.5, -0.5])
    obs, actions, returns, _, _ = make_batch(rng, "continuous", 3, 2, 5)
    nets.a2c_loss(model, obs, actions, returns)
    np.testing.assert_array_equal(model.flat_grads, np.concatenate([g.ravel() for g in model.grads.values()]))
    model.flat_params *= 0.0  # the layers compute with the same memory
    head, values = model.forward(obs)
    assert not head.any() and not values.any()


def test_same_seed_same_weights_and_dtype():
    a = nets.ActorCritic(4, "continuous", 2, np.random.default_rng(7), dtype=np.float32)
    b = nets.ActorCritic(4, "continuous", 2, np.random.default_rng(7), dtype=np.float32)
    c = nets.ActorCritic(4, "continuous", 2, np.random.default_rng(8), dtype=np.float32)
    assert a.params.keys() == b.params.keys()
    for k in a.params:
        assert a.params[k].dtype == np.float32
        np.testing.assert_array_equal(a.params[k], b.params[k])
    assert not np.array_equal(a.params["pi_trunk.0.W"], c.params["pi_trunk.0.W"])
    assert a.forward(np.ones((2, 4)))[0].dtype == np.float32


def trained_pair(rng):
    model = nets.ActorCritic(3, "continuous", 2, rng, arch="shared")
    opt = nets.RMSProp(model.params)
    obs, actions, returns, _, _ = make_batch(rng, "continuous", 3, 2, 5)
    for _ in range(3):
        nets.a2c_loss(model, obs, actions, returns)
        opt.step(model.grads)
    return model, opt


def test_save_load_round_trip(tmp_path):
    model, opt = trained_pair(np.random.default_rng(0))
    path = str(tmp_path / "model.npz")
    runs.write_checkpoint(path, model, opt, {"obs_rms/mean": np.arange(3.0)})
    fresh = nets.ActorCritic(3, "continuous", 2, np.random.default_rng(1), arch="shared")
    fresh_opt = nets.RMSProp(fresh.params)
    extra = runs.read_checkpoint(path, fresh, fresh_opt)
    for k in model.params:
        np.testing.assert_array_equal(fresh.params[k], model.params[k])
        np.testing.assert_array_equal(fresh_opt.state[k], opt.state[k])
    np.testing.assert_array_equal(extra["obs_rms/mean"], np.arange(3.0))
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]  # no temporary file left


def test_load_into_another_shape_is_a_clear_error(tmp_path):
    model, opt = trained_pair(np.random.default_rng(0))
    path = str(tmp_path / "model.npz")
    runs.write_checkpoint(path, model, opt)
    other = nets.ActorCritic(3, "continuous", 2, np.random.default_rng(0), hidden=(32, 32), arch="shared")
    with pytest.raises(ValueError, match=r"pi_head\.W has shape \(64, 2\) but this network needs \(32, 2\)"):
        runs.read_checkpoint(path, other)
    separate = nets.ActorCritic(3, "continuous", 2, np.random.default_rng(0), arch="separate")
    with pytest.raises(ValueError, match="saved from another network"):
        runs.read_checkpoint(path, separate)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    model, opt = trained_pair(np.random.default_rng(0))
    path = tmp_path / "model.npz"
    runs.write_checkpoint(str(path), model, opt)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        runs.read_checkpoint(str(path), model)


def test_nothing_imports_an_autograd_framework():
    root = pathlib.Path(__file__).resolve().parents[1]
    pattern = re.compile(r"^\s*(import|from)\s+(torch|jax|tensorflow)\b", re.M)
    files = [p for p in root.rglob("*.py") if not any(part.startswith(".") for part in p.relative_to(root).parts)]
    assert len(files) >= 3
    offenders = [str(p) for p in files if pattern.search(p.read_text())]
    assert offenders == []
