"""The command line of a2cer.py: per-environment presets, the check of every setting, ``--help``, and what the
terminal shows at the start of a run, while it trains (``ProgressLine``) and at its end, and its Ctrl-C.

``--help`` lists the flags in the paper's order (Algorithm 1; replay, Sec. III-B; networks and
optimiser; environment; run outputs; evaluation), each with the docstring of its ``Config`` field and
its default, and ends with the presets, written as the flags they stand for.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import json
import math
import os
import shlex
import signal
import sys
import textwrap
import time
import typing
from collections import deque
from typing import Literal

import numpy as np

from envs import InputError, check_env_id, is_atari
from replay import ReplayBuffer

# Tianshou's MuJoCo A2C benchmark settings (16 envs x 5 steps, RMSProp lr 7e-4 decayed linearly,
# GAE 0.95, return normalisation, log-std initialised to -0.5), with the entropy bonus off: in our
# Hopper tuning runs (1M steps, seed 1, before the reward-scaling fix) entropy 0.01 ended at 883, entropy 0 at 999.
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
# 2.5M agent steps are 10M emulator frames (frame skip 4), the budget of docs/results.md's Atari table.
ATARI_A2C = {"arch": "shared", "hidden": (512,), "rms_tf_like": True, "total_steps": 2_500_000}

# Per-environment presets: applied by ``a2cer.preset_config`` and the CLI, any explicit flag overrides them.
PRESETS: dict[str, dict] = {
    # RL Baselines3 Zoo a2c.yml (n_envs 8, ent_coef 0.0), with baselines' lr decay to 0 (PAPER) and TensorFlow's
    # RMSProp over 500k steps (docs/results.md, "The headline command"): tuned on seeds 11-15, it ended at a
    # running mean >= 475 on seeds 1-10, 10/10 with --buffer 10 --sample 5 and 10/10 with --buffer 0. At a
    # constant lr over 1M steps, replay with the Zoo settings collapsed on 7 of 10 seeds (6 ended near 9).
    "CartPole-v1": {"nenvs": 8, "ent_coef": 0.0, "lr_schedule": "linear", "rms_tf_like": True, "total_steps": 500_000},
    # RL Baselines3 Zoo a2c.yml (MountainCar-v0: n_envs 16, ent_coef 0.0, normalize: VecNormalize's
    # observation and reward normalisation). With observations only, our median was -129.6 at 1M.
    "MountainCar-v0": {"nenvs": 16, "ent_coef": 0.0, "norm_obs": True, "norm_reward": True},
    # Our tuning runs (docs/results.md; 3 seeds each of lr 1e-3, 2e-3 and 3e-3 with 8 envs): 8 envs,
    # lr 3e-3 decayed linearly over 300k steps (docs/results.md's budget), no entropy bonus, observation
    # normalisation (on for MuJoCo anyway).
    "InvertedPendulum-v5": {
        "nenvs": 8,
        "lr": 3e-3,
        "lr_schedule": "linear",
        "ent_coef": 0.0,
        "norm_obs": True,
        "total_steps": 300_000,
    },
    # Hopper: log-std 0 and lr 1e-3. Our runs, seeds 1-3 at 1M, before the reward-scaling fix: the settings
    # above stood still on two seeds (999, 998: 1000 steps of the alive bonus); log-std 0 hopped on all three
    # but fell often (median 975); entropy 0.01 (Tianshou's) 883 and 898; 4 envs 985; log-std 0 with lr 1e-3
    # median 1258. Seeds 1-5 after the fix: median 576 (374 to 1019), below the 1000 target (docs/results.md);
    # seeds 1-3 re-run after it: log-std 0 with lr 7e-4 950, the settings above 1055 with two seeds standing.
    "Hopper-v5": {**MUJOCO_A2C, "log_std_init": 0.0, "lr": 1e-3},
    # HalfCheetah: 4 envs, four times the updates per env step (the Zoo's A2C, 3041, uses 1 env). Our
    # runs, seeds 1-3 at 1M: median 1530 with 4 envs, 1327 with 16; seeds 1-5 after the fix: 1408 with 4.
    # Replay with V-trace collapses with 4 envs (4 of 5 seeds) and not with --nenvs 16 (0 of 10).
    "HalfCheetah-v5": {**MUJOCO_A2C, "nenvs": 4},
    "Humanoid-v5": {**MUJOCO_A2C, "total_steps": 2_000_000},  # docs/results.md's budget
    # Atari: Breakout and BeamRider press FIRE after resets and lost lives, as baselines does (it also
    # does for Pong, which serves by itself; our Pong runs were made without).
    "PongNoFrameskip-v4": ATARI_A2C,
    "BreakoutNoFrameskip-v4": {**ATARI_A2C, "fire_reset": True},
    "BeamRiderNoFrameskip-v4": {**ATARI_A2C, "fire_reset": True},
}

# OpenAI baselines' a2c.learn() defaults, our reading of the paper's settings for the baseline and for replay
# alike (Sec. IV-A, IV-B: "identical to the baseline architecture", built on "OpenAI resource"): 16 envs x 5
# steps; RMSProp lr 7e-4 decayed linearly to 0 over the run, alpha 0.99, eps 1e-5 inside the square root with
# the accumulator starting at 1 (TensorFlow's); entropy 0.01, value weight 0.5, global clipping 0.5, gamma 0.99,
# n-step returns; one 64-64 tanh trunk shared by the policy and value heads (for images the Nature CNN and a
# dense 512, as baselines' Atari A2C); no normalisation.
PAPER = {
    "nenvs": 16,
    "nsteps": 5,
    "lr": 7e-4,
    "lr_schedule": "linear",
    "lr_decay_start": 0,
    "rms_alpha": 0.99,
    "rms_eps": 1e-5,
    "rms_tf_like": True,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "gamma": 0.99,
    "gae_lambda": 1.0,
    "arch": "shared",
    "hidden": (64, 64),
    "activation": "tanh",
    "log_std_init": 0.0,
    "norm_obs": False,
    "norm_reward": False,
}


def preset_settings(env: str, preset: str) -> dict:
    """The settings of ``--preset`` for ``env``: "env" (PRESETS), "paper" (PAPER), "none" (no settings).

    >>> preset_settings("Hopper-v5", "paper")["arch"], preset_settings("Hopper-v5", "env")["norm_obs"]
    ('shared', True)
    >>> preset_settings("Hopper-v5", "none")
    {}
    """
    if preset == "paper" and not is_atari(env):
        return PAPER
    if preset == "paper":  # on Atari the CNN and FIRE of the env's preset, but not its budget: a2cer's default
        cnn = {k: v for k, v in PRESETS.get(env, {}).items() if k != "total_steps"}
        return {**cnn, **PAPER, "hidden": (512,)}
    return PRESETS.get(env, {}) if preset == "env" else {}


HELP_GROUPS: dict[str, tuple[str, ...]] = {
    "Algorithm 1: the A2C loop": (
        "nenvs", "nsteps", "total_steps", "gamma", "gae_lambda", "ent_coef", "vf_coef", "max_grad_norm", "seed",
    ),
    "replay (Sec. III-B)": ("buffer", "sample", "prioritized", "temperature", "correction"),
    "networks and optimiser": (
        "hidden", "arch", "activation", "log_std_init", "dtype",
        "lr", "lr_schedule", "lr_decay_start", "rms_alpha", "rms_eps", "rms_tf_like",
    ),
    "environment": ("env", "preset", "norm_obs", "norm_reward", "fire_reset", "workers"),
    "run outputs and checkpoints": (
        "logdir", "save", "load", "overwrite", "resume", "log_interval", "save_interval", "quiet",
    ),
}  # fmt: skip
"""Each Config field's --help group, in the paper's order (the evaluation flags follow)."""

EXAMPLES = """\
examples:
  python a2cer.py --env CartPole-v1 --buffer 10 --sample 5      replay: 10 kept, 5 replayed per thread
  python a2cer.py --env CartPole-v1 --buffer 0                  the A2C baseline
  python a2cer.py --resume runs/CartPole-v1__b10_s5__seed1      continue a stopped run
  python a2cer.py --load runs/CartPole-v1__b10_s5__seed1/model.npz --eval 10 --record cartpole.gif"""


def flag(name: str) -> str:
    """The command-line flag of a Config field: ``total_steps`` -> ``--total-steps``."""
    return "--" + name.replace("_", "-")


def as_flags(settings: dict) -> str:
    """Settings written as the flags that give them.

    >>> as_flags({"nenvs": 8, "hidden": (512,), "norm_obs": True, "workers": False})
    '--nenvs 8 --hidden 512 --norm-obs --no-workers'
    """
    words = []
    for name, value in settings.items():
        if isinstance(value, bool):
            words.append(flag(name) if value else "--no-" + name.replace("_", "-"))
        elif isinstance(value, tuple):
            words.append(f"{flag(name)} {' '.join(str(v) for v in value)}")
        else:
            words.append(f"{flag(name)} {value}")
    return " ".join(words)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each dataclass field, read from the class source (the --help text)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = nxt.value.value
    return docs


def shown_default(value) -> str:
    """A default as it is typed on the command line: ``64 64``, ``on``/``off``; '' when the docstring says it."""
    if value is None or value == "":
        return ""
    if isinstance(value, bool):
        return " (default: on)" if value else " (default: off)"
    if isinstance(value, tuple):
        return f" (default: {' '.join(str(v) for v in value)})"
    return f" (default: {value})"


def build_parser(config_cls: type) -> argparse.ArgumentParser:
    """The argparse parser of a2cer.py: one flag per field of ``config_cls`` (a2cer.Config), in HELP_GROUPS."""
    epilog = EXAMPLES + "\n\npresets (--preset env, the default, sets them for --env; a flag you give wins):\n"
    epilog += "\n".join(f"  {env:<24} {as_flags(settings)}" for env, settings in PRESETS.items())
    paper = textwrap.fill(as_flags(PAPER), 110, initial_indent="  ", subsequent_indent="  ")
    epilog += f"\n\n--preset paper (OpenAI baselines' A2C defaults: the paper's baseline, as we read it):\n{paper}"
    parser = argparse.ArgumentParser(
        prog="a2cer.py",
        description=textwrap.fill(
            "A2C with experience replay (the paper's Algorithm 1) in plain NumPy. The defaults shown are "
            "a2cer.Config's; --env's preset (listed at the end) replaces some of them, and a flag you give wins.",
            100,
        ),
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    docs, hints, defaults = field_docs(config_cls), typing.get_type_hints(config_cls), config_cls()
    for title, names in HELP_GROUPS.items():
        group = parser.add_argument_group(title)
        for name in names:
            if name == "resume":
                group.add_argument(
                    "--resume",
                    metavar="DIR",
                    help="Continue the run in DIR from its last checkpoint (only DIR is written).",
                )
                continue
            hint, default = hints[name], getattr(defaults, name)
            kw: dict = {"help": docs[name] + shown_default(default), "default": argparse.SUPPRESS}
            if hint in (bool, bool | None):
                kw["action"] = argparse.BooleanOptionalAction
            elif typing.get_origin(hint) is Literal:
                kw["choices"] = typing.get_args(hint)
            elif typing.get_origin(hint) is tuple:
                kw.update(type=int, nargs="+", metavar="SIZE")
            else:
                kw.update(type=type(default), metavar=name.upper())
            group.add_argument(flag(name), **kw)
    group = parser.add_argument_group("evaluation")
    group.add_argument(
        "--eval",
        type=int,
        metavar="EPISODES",
        help="Run the --load model (or <logdir>/model.npz) for EPISODES episodes and report its return.",
    )
    group.add_argument("--record", metavar="FILE.gif", help="With --eval: also save one episode as an animated GIF.")
    return parser


RESUME_OVERRIDES = {"total_steps", "quiet", "log_interval", "save_interval"}
"""The settings that ``--resume`` may change; every other one is the run's own."""


def config_from_dict(config_cls: type, stored: dict, **overrides):
    """A ``config_cls`` (a2cer.Config) from a config.json or checkpoint dict (lists back to tuples), with
    ``overrides``; fields of another version of the project are left out, missing ones get their defaults.
    InputError for a value not of its field's type (a file edited by hand): ``validate`` checks the ranges."""
    if not isinstance(stored, dict):
        raise InputError(f"the stored settings are {type(stored).__name__}, not a dict of them: edited by hand?")
    fields = {f.name: f.default for f in dataclasses.fields(config_cls)}
    values = {k: v for k, v in stored.items() if k in fields}
    for k, v in values.items():
        if not of_type(v, fields[k]):
            raise InputError(f"the stored {k} is {v!r}, not of type {type(fields[k]).__name__}: edited by hand?")
    values["hidden"] = tuple(values.get("hidden", config_cls.hidden))
    return config_cls(**{**values, **overrides})


def of_type(value, default) -> bool:
    """Whether a stored ``value`` fits a field whose default is ``default`` (a float field takes an int, an int
    field a whole float; a field defaulting to None takes a bool, as ``norm_obs``; a tuple one a list of ints)."""
    if isinstance(default, tuple):
        return isinstance(value, list | tuple) and all(isinstance(x, int) and not isinstance(x, bool) for x in value)
    if default is None or isinstance(default, bool):
        return value is None and default is None or isinstance(value, bool)
    if isinstance(default, int | float):  # an int field takes 400.0 too: the API accepts total_steps=4e2
        number = isinstance(value, int | float) and not isinstance(value, bool)
        return number and (isinstance(default, float) or float(value).is_integer())
    return isinstance(value, type(default))


def differing_settings(stored: dict, config) -> list[tuple[str, object, object]]:
    """(setting, stored value, ``config``'s) where a stored config (config.json's, a checkpoint's) differs, in field
    order: all but RESUME_OVERRIDES and where the run writes or how it starts (a key missing there is the same)."""
    ours = json.loads(json.dumps(dataclasses.asdict(config)))  # as stored: tuples as lists
    paths = {"logdir", "save", "load", "resume", "overwrite"}
    return [(k, stored[k], v) for k, v in ours.items() if k not in RESUME_OVERRIDES | paths and stored.get(k, v) != v]


def parse(config_cls: type, argv: list[str] | None) -> tuple[dict, str | None, int | None, str | None]:
    """The flags given on the command line. -> (the Config fields given, --resume DIR, --eval, --record).

    A malformed flag (``--total-steps abc``) raises InputError, as every bad input: one line on stderr and exit 2.
    """
    parser = build_parser(config_cls)

    def malformed(message: str):
        raise InputError(f"{message} (see --help)")

    parser.error = malformed
    args = vars(parser.parse_args(argv))
    if "hidden" in args:
        args["hidden"] = tuple(args["hidden"])
    episodes, gif = args.pop("eval", None), args.pop("record", None)
    if gif and episodes is None:
        raise InputError("--record goes with --eval: python a2cer.py --load MODEL --eval 1 --record FILE.gif")
    if gif and os.path.splitext(gif)[1].lower() != ".gif":  # not ".gif" alone, a name with no extension
        raise InputError(f"--record writes an animated GIF: give a FILE.gif, not {gif}")
    if episodes is not None and episodes < 1:
        raise InputError(f"--eval needs 1 or more episodes, got {episodes}")
    return args, args.pop("resume", None), episodes, gif


def validate(config) -> None:
    """Raise InputError, saying what to change, for any setting out of range or contradicting another."""
    check_env_id(config.env)
    positive = ("nenvs", "nsteps", "total_steps", "lr", "temperature", "max_grad_norm", "rms_eps")
    positive += ("log_interval", "save_interval")
    for name in positive:
        if not getattr(config, name) > 0:
            raise InputError(f"{flag(name)} must be positive, got {getattr(config, name)}")
    for name in ("buffer", "sample", "ent_coef", "vf_coef", "lr_decay_start", "seed"):
        if getattr(config, name) < 0:
            raise InputError(f"{flag(name)} must be 0 or more, got {getattr(config, name)}")
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(f"{flag(f.name)} must be a finite number, got {value}")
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
    for name, hint in typing.get_type_hints(type(config)).items():  # the choices of --preset, --correction, ...
        if typing.get_origin(hint) is Literal and getattr(config, name) not in typing.get_args(hint):
            choices = ", ".join(typing.get_args(hint))
            raise InputError(f"{flag(name)} must be one of {choices}, got {getattr(config, name)!r}")


# ----------------------------------------------------------------------------------------------
# What the terminal shows at the start and the end of a run.


def print_start(config, preset_flags: str, replay: ReplayBuffer | None, step: int) -> None:
    """The run's first lines (none with --quiet): its shape, the preset it got, replay memory, where a resume starts."""
    if config.quiet:
        return
    prioritized = f", prioritized (temperature {config.temperature:g})" if config.prioritized else ""
    target = prioritized + ("" if config.correction == "none" else f", correction {config.correction}")
    print(f"A2CER on {config.env}: {config.nenvs} threads x {config.nsteps} steps, buffer {config.buffer}, "
          f"sample {config.sample}{target}; outputs in {config.logdir}")  # fmt: skip
    if preset_flags:
        wins = "kept by the resume" if config.resume else "a flag you give wins"  # a resume changes no setting
        print(f"preset for {config.env} (--preset {config.preset}): {preset_flags} ({wins})")
    elif config.preset == "env" and config.env not in PRESETS:
        print(f"no preset for {config.env}: the defaults of --help (presets: {', '.join(PRESETS)})")
    per_update = config.nenvs * config.nsteps
    if config.total_steps % per_update:
        steps = -(-config.total_steps // per_update) * per_update
        print(f"--total-steps {config.total_steps:,} is trained as {steps:,}: whole updates of {per_update} steps")
    if replay is not None:
        print(f"replay storage: {replay.data.nbytes / 2**10:,.0f} KiB, preallocated (stays flat)")
    if config.resume:
        print(f"resuming {config.logdir} at step {step:,} (episodes in flight restart)")


def typed_path(path: str) -> str:
    """``path`` as the user would type it: relative inside the current folder (``./-x``: a word starting with a dash
    would read as a flag), else absolute."""
    here = os.path.relpath(path)
    if here.startswith(".."):
        return os.path.abspath(path)
    return f"./{here}" if here.startswith("-") else here


def command(script: str, *args: str) -> str:
    """This interpreter running ``script`` with ``args``, as the user would paste it: paths relative inside the
    current folder (``.venv/bin/python``), else absolute; every word quoted where the shell needs it."""
    return " ".join(shlex.quote(word) for word in (typed_path(sys.executable), typed_path(script), *args))


def end_message(
    step: int, wall: str, count: int, mean: float | None, threshold: float | None, first: float | None,
    signal_name: str | None = None,
) -> str:  # fmt: skip
    """The line that says how a run ended: ``mean`` of the last ``count`` (at most 100) episodes against the
    env's reward ``threshold``, which the running mean first reached at step ``first``.

    >>> end_message(400_000, "25 s", 100, 500.0, 475.0, 151_872)
    'solved: running mean 500.0 >= 475 at step 400,000 (25 s), first at step 151,872'
    >>> end_message(400_000, "25 s", 100, 9.4, 475.0, 245_160)
    'not solved: running mean 9.4 < 475 at step 400,000 (25 s); it reached 475 at step 245,160, then fell'
    >>> end_message(160, "0 s", 0, None, -110.0, None)
    'done: 160 steps (0 s); no episode has finished yet: give more --total-steps'
    >>> end_message(800, "0 s", 7, 21.3, 475.0, None)
    'done: 800 steps (0 s); mean return of the 7 episodes so far 21.3 (the metric needs 100)'
    >>> end_message(800, "0 s", 7, 21.3, 475.0, None, "SIGINT")
    'stopped by SIGINT at step 800 (0 s): checkpoint written, logs flushed; mean return of the 7 episodes so far 21.3'
    """
    so_far = f"mean return of the {count} episodes so far {mean:.1f}" if mean is not None and count < 100 else ""
    if signal_name:
        head = f"stopped by {signal_name} at step {step:,} ({wall}): checkpoint written, logs flushed"
        return head if mean is None else f"{head}; {so_far or f'running mean {mean:.1f}'}"
    if mean is None:
        return f"done: {step:,} steps ({wall}); no episode has finished yet: give more --total-steps"
    if so_far:
        return f"done: {step:,} steps ({wall}); {so_far} (the metric needs 100)"
    at = f"at step {step:,} ({wall})"
    if threshold is None:
        return f"done: running mean of the last 100 episodes {mean:.1f} {at}"
    if mean >= threshold:
        return f"solved: running mean {mean:.1f} >= {threshold:g} {at}, first at step {first:,.0f}"
    reached = f"; it reached {threshold:g} at step {first:,.0f}, then fell" if first is not None else ""
    return f"not solved: running mean {mean:.1f} < {threshold:g} {at}{reached}"


class ProgressLine:
    """One status line: redrawn in place on a terminal (every 0.5 s), a plain line every 10 s otherwise."""

    def __init__(self, total_steps: int, quiet: bool, start_step: int = 0):
        self.total, self.quiet, self.start_step = total_steps, quiet, start_step
        self.tty = sys.stdout.isatty()
        self.t0 = self.last = time.time()
        self.ended = False

    def steps_per_second(self, step: int) -> float:
        return (step - self.start_step) / max(time.time() - self.t0, 1e-9)

    def show(self, step: int, recent: deque, force: bool = False) -> None:
        now = time.time()
        if self.quiet or not (force or now - self.last >= (0.5 if self.tty else 10.0)):
            return
        self.last = now
        sps = self.steps_per_second(step)
        mean = f"{np.mean(recent):8.2f}" if recent else "     n/a"
        eta = max(self.total - step, 0) / max(sps, 1e-9)
        eta_text = f"{eta:6.0f}s" if eta < 3600 else f"{eta // 3600:3.0f}h{eta % 3600 // 60:02.0f}m"
        line = f"step {step:>10,}/{self.total:,}  {sps:7.0f} steps/s  return(100) {mean}  ETA {eta_text}"
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", flush=True)

    def done(self) -> None:
        """End the redrawn line, once (``finish`` does before its last lines; the run's cleanup does too)."""
        if self.tty and not self.quiet and not self.ended:
            print()
        self.ended = True


class Terminated(KeyboardInterrupt):
    """SIGTERM where no stop handler runs (a2cer.py's start-up, --eval, bench.py): it ends the command as a Ctrl-C
    does (env workers closed, one line), not at the default action (each env worker's traceback)."""


def terminate(signum: int, _frame) -> None:
    """The SIGTERM handler of a2cer.py outside the training loop's (``catch_stop_signals``) and of bench.py."""
    signal.signal(signum, signal.SIG_IGN)  # once: a second kill must not cut the clean-up short
    raise Terminated


def interrupted(script: str, e: KeyboardInterrupt) -> int:
    """The one line of a command that a Ctrl-C or ``Terminated`` ended; -> its exit code, 130 or 143."""
    killed = isinstance(e, Terminated)
    print(f"{script}: {'stopped by SIGTERM' if killed else 'interrupted'}", file=sys.stderr)
    return 128 + (signal.SIGTERM if killed else signal.SIGINT)


def catch_stop_signals(cleanup: contextlib.ExitStack) -> dict:
    """SIGINT, SIGTERM and SIGHUP set ``stop["signal"]`` (their name) instead of ending the process, so the loop
    can end after the current update with a checkpoint. The old handlers return when ``cleanup`` closes.
    """
    stop: dict = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signal.Signals(signum).name

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: the terminal was closed
        cleanup.callback(signal.signal, sig, signal.signal(sig, on_signal))
    return stop
