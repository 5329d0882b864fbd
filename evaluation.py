"""Running a trained policy: its mean return over whole episodes, and one episode as an animated GIF.

Both act with the policy's most likely action (``dist.mode()``) and the checkpoint's normalisation
statistics, frozen; ``a2cer.load_policy`` gives the envs and the network they take.
"""

from __future__ import annotations

import os

import numpy as np

import nets
import plots
import runs
from envs import Envs, InputError, atari_wrappers


def report(path: str, episodes: int, gif: str | None, load_policy) -> None:
    """``--eval EPISODES [--record FILE.gif]``: print the checkpoint's mean return, and write the GIF.

    ``load_policy(nenvs)`` gives (config, envs, model) of the checkpoint at ``path``.
    """
    if gif:
        runs.check_writable(gif, "--record")  # before the evaluation, not after it
    returns = evaluate(*load_policy(min(episodes, 16))[1:], episodes)
    n = f"{len(returns)} episode{'s' if len(returns) > 1 else ''}"
    print(f"{path}: mean return {returns.mean():.2f} +/- {returns.std():.2f} over {n} (most likely action)")
    if gif:
        config, envs, model = load_policy(1)
        steps = record_gif(envs, model, config.fire_reset, gif, config.seed)
        print(f"wrote {gif}: one episode of {steps} steps")


def evaluate(envs: Envs, model: nets.ActorCritic, episodes: int) -> np.ndarray:
    """Run ``episodes`` episodes on ``envs`` (then closed); -> their raw returns.

    Each of the N parallel envs runs a fixed quota of episodes, so short episodes are not over-represented.
    """
    n = envs.num_envs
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


def record_gif(
    envs: Envs,
    model: nets.ActorCritic,
    fire_reset: bool,
    gif: str,
    seed: int = 0,
    max_frames: int = 500,
    every: int = 2,
) -> int:
    """One episode on ``envs.env_id`` (most likely action), every ``every``-th frame, as an animated GIF.

    ``envs`` provides the frozen normalisation statistics (and is closed); the episode runs in a fresh
    ``render_mode="rgb_array"`` env with training's preprocessing. Frames are drawn with matplotlib's
    Pillow writer into a temporary file, renamed to ``gif`` (Pillow merges repeated frames). -> the episode's steps.
    """
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame renders off-screen; no display needed
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo without a screen: EGL (MUJOCO_GL=osmesa is the other)
    try:
        kwargs, wrappers = atari_wrappers(envs.env_id, fire_reset)
        env = gym.make(envs.env_id, render_mode="rgb_array", **kwargs)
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
        gl = (
            f"; MUJOCO_GL={os.environ['MUJOCO_GL']} was used, try MUJOCO_GL=osmesa" if "MUJOCO_GL" in os.environ else ""
        )
        raise InputError(f"cannot render {envs.env_id} ({type(e).__name__}: {e}){gl}") from None
    finally:
        envs.close()
    steps, frames = len(frames) - 1, frames[::every]
    height, width = frames[0].shape[:2]
    fig = plt.figure(figsize=(width / 200, height / 200), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.axis("off")
    image = ax.imshow(frames[0])
    writer = PillowWriter(fps=max(1, fps // every))
    try:
        with plots.via_temporary(gif) as tmp, writer.saving(fig, tmp, dpi=100):  # the GIF closed, then renamed
            for frame in frames:
                image.set_data(frame)
                writer.grab_frame()
    finally:
        plt.close(fig)
    return steps
