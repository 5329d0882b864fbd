"""The paper's evaluation metric (Sec. III-C) and learning curves from run directories.

Sec. III-C: "the returns of each trajectory for each thread is sorted according to the time it is
generated. The typical running average methods is applied on the sorted reward." We sort all threads'
episodes by the environment step at which they ended (``monitor.csv``'s ``step`` column; ties keep the
thread order) and take the running mean over the last ``window`` episodes.

    python plots.py runs/CartPole-v1__b10_s5__seed1          # -> runs/CartPole-v1__b10_s5__seed1/curves.png
    python plots.py runs/CartPole-v1__b0_s0__seed1 runs/CartPole-v1__b10_s5__seed1 -o curves.png
    python plots.py --table2 runs/table2                     # the grid of Table II -> runs/table2/table2.png
    python plots.py runs/atari/*/* --at 500000 1250000 2500000  # a table: each run's running mean at those steps

Runs that differ only in their seed form one curve: the mean over seeds with a band of one standard
deviation, up to where the shortest seed ends (at a constant learning rate ``--total-steps`` is only a
run's length, so seeds resumed to different lengths stay one curve). Only ``monitor.csv`` and
``config.json`` are read, so runs made elsewhere plot too.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import os
import sys

import numpy as np

# The settings of our Table II runs (Sec. IV-B), for ``sweep.py --table2`` and ``plots.py --table2``.
# Column (A) varies the buffer size at a fixed sample size, (B) the sample size at a fixed buffer size,
# (C) compares prioritised with uniform sampling at that buffer and sample; each panel has the baseline.
# Each grid holds every size the paper's panels show for its envs (some panels show fewer); the fixed
# sizes and the budgets (20x-600x below the paper's axes, which end at 2.5e7-6e8 steps) are ours: it states neither.
TABLE2_GRIDS = {
    "classic": {"buffers": (5, 10, 20, 50, 100), "sample": 5, "samples": (5, 10, 20), "buffer": 20},
    "mujoco": {"buffers": (2, 5, 10), "sample": 2, "samples": (2, 5), "buffer": 10},
}
# env -> (grid, default total steps, the running-mean return that counts as solved)
TABLE2_ENVS = {
    "CartPole-v1": ("classic", 500_000, 475.0),  # the CartPole preset's budget
    "MountainCar-v0": ("classic", 1_000_000, -120.0),
    "InvertedPendulum-v5": ("classic", 300_000, 950.0),
    "Hopper-v5": ("mujoco", 1_000_000, 1000.0),
    "HalfCheetah-v5": ("mujoco", 1_000_000, 1500.0),
    "Humanoid-v5": ("mujoco", 2_000_000, 400.0),
}


def table2_settings(env: str) -> list[str]:
    """The a2cer.py flags of every Table II setting for ``env``: baseline, columns (A), (B), (C)."""
    g = TABLE2_GRIDS[TABLE2_ENVS[env][0]]
    settings = ["--buffer 0"]
    settings += [f"--buffer {b} --sample {g['sample']}" for b in g["buffers"]]
    settings += [f"--buffer {g['buffer']} --sample {s}" for s in g["samples"]]
    settings.append(f"--buffer {g['buffer']} --sample {g['sample']} --prioritized")
    return list(dict.fromkeys(settings))  # (A) and (B) share their fixed point


class RunDirError(ValueError):
    """A run directory that is missing or whose files cannot be read."""


def read_monitor(run_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, returns) of every finished episode of a run, sorted by the step at which it ended; a last row cut
    short (a full disk or a kill while the run wrote it: no newline at its end) is left out, as --resume drops it."""
    path = os.path.join(run_dir, "monitor.csv")
    if not os.path.isfile(path):
        raise not_a_run(run_dir, "monitor.csv")
    try:
        with open(path) as f:
            text = f.read()  # UnicodeDecodeError (a ValueError): not a text file
        lines = text.splitlines()[: None if text.endswith("\n") or text.count("\n") < 2 else -1]
        header = lines[1].split(",") if len(lines) > 1 else []
        if not lines[0].startswith("#") or not {"r", "step"} <= set(header):
            raise ValueError("not in the Monitor format: a #{...} line, then r,l,t,thread,step")
        body = lines[2:]  # no rows yet: empty arrays (np.loadtxt would warn)
        rows = np.loadtxt(body, delimiter=",", ndmin=2).reshape(-1, len(header)) if body else np.zeros((0, len(header)))
    except OSError as e:  # unreadable: bad input (exit 2), not a write that failed
        raise RunDirError(f"{run_dir}: cannot read monitor.csv ({e.strerror})") from None
    except (ValueError, IndexError) as e:
        raise RunDirError(f"{run_dir}: malformed monitor.csv ({e})") from None
    steps, returns = rows[:, header.index("step")], rows[:, header.index("r")]
    order = np.argsort(steps, kind="stable")
    return steps[order], returns[order]


def not_a_run(run_dir: str, missing: str) -> RunDirError:
    """The error for a folder that is not a run's (no ``missing`` file), naming the runs one or two levels below it."""
    if not os.path.isdir(run_dir):
        return RunDirError(f"{run_dir}: no such folder: give the folder of a run (its --logdir)")
    found = [glob.glob(os.path.join(glob.escape(run_dir), depth, "config.json")) for depth in ("*", "*/*")]
    below = sorted(os.path.dirname(path) for paths in found for path in paths)
    what = f"{run_dir} is not an a2cer.py run folder (no {missing})"
    if not below:
        return RunDirError(f"{what}: give the folder of a run (its --logdir)")
    return RunDirError(f"{what}; the runs in it: {' '.join(below[:4])}{' ...' if len(below) > 4 else ''}")


def read_config(run_dir: str) -> dict:
    """The ``config`` block of a run's config.json, with the fields a table or legend names (env, seed, buffer,
    sample)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise not_a_run(run_dir, "config.json")
    try:
        with open(path) as f:
            config = json.load(f)["config"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunDirError(f"{run_dir}: cannot read config.json ({type(e).__name__}: {e})") from None
    if not isinstance(config, dict):
        raise RunDirError(f"{run_dir}: config.json has no config block: not a run's, or edited by hand")
    if missing := [k for k in ("env", "seed", "buffer", "sample") if k not in config]:
        raise RunDirError(f"{run_dir}: config.json has no {', '.join(missing)}: not a run's, or edited by hand")
    return config


def running_mean(returns: np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of the last ``window`` returns at each episode (fewer at the start). (E,) -> (E,)."""
    c = np.concatenate([[0.0], np.cumsum(returns)])
    i = np.arange(1, len(returns) + 1)
    lo = np.maximum(0, i - min(window, len(returns)))  # a window past the first episode: all of them
    return (c[i] - c[lo]) / (i - lo)


def steps_to_threshold(steps: np.ndarray, returns: np.ndarray, threshold: float, window: int = 100) -> float | None:
    """The first step at which the running mean over a full window reaches ``threshold`` (None if never)."""
    rm = running_mean(returns, window)
    hit = np.flatnonzero((rm >= threshold) & (np.arange(len(rm)) >= window - 1))
    return float(steps[hit[0]]) if len(hit) else None


def running_mean_at(steps: np.ndarray, returns: np.ndarray, at: float, window: int = 100) -> float | None:
    """``running_mean`` at env step ``at``: over the last ``window`` episodes that ended by then (None: none had)."""
    ended = int(np.searchsorted(steps, at, side="right"))
    return float(running_mean(returns[:ended], window)[-1]) if ended else None


def steps_done(run_dir: str, steps: np.ndarray) -> int:
    """Env steps a run has trained, as far as its files show: its last episode's, or summary.json's if more
    (the steps after the last episode of a finished part; a later part killed before its end writes none)."""
    last = int(steps[-1]) if len(steps) else 0
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            return max(last, int(json.load(f)["steps"]))
    except (OSError, ValueError, KeyError, TypeError):
        return last


def table_at(run_dirs: list[str], at: list[int], window: int = 100) -> str:
    """A Markdown table: per run its env, seed and running mean at each step of ``at`` ("-": not trained that
    far; "none": no episode had ended by then)."""
    lines = ["| run | env | seed | " + " | ".join(f"at {a:,} steps" for a in at) + " |"]
    lines.append("|---" * (3 + len(at)) + "|")
    for d in run_dirs:
        config, (steps, returns) = read_config(d), read_monitor(d)
        done = steps_done(d, steps)
        cells = []
        for a in at:
            value = running_mean_at(steps, returns, a, window)
            cells.append("-" if done < a else "none" if value is None else f"{value:.1f}")
        lines.append(f"| {d} | {config['env']} | {config['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def label(config: dict) -> str:
    """The paper's legend names: Baseline, Buffer size B / Sample size S, Prioritized, V-trace."""
    if config["buffer"] == 0:
        return "Baseline"
    text = f"Buffer size {config['buffer']}, sample size {config['sample']}"
    if config.get("prioritized"):
        text += ", prioritized"
    if config.get("correction", "none") != "none":
        text += f", {config['correction']}"
    return text


NOT_A_SETTING = ("seed", "logdir", "save", "load", "quiet", "overwrite", "resume", "log_interval", "save_interval")


def not_a_setting(config: dict) -> tuple[str, ...]:
    """The fields of ``config`` that do not change what a run learns: NOT_A_SETTING, and ``total_steps``
    unless the learning rate decays over it (``--lr-schedule linear``); at a constant rate it is only the
    run's length, so seeds resumed to different lengths stay one curve."""
    if config.get("lr_schedule", "constant") == "constant":
        return (*NOT_A_SETTING, "total_steps")
    return NOT_A_SETTING


def setting(config: dict) -> tuple:
    """The fields of ``config`` that change what a run learns, as sorted (name, value) pairs."""
    ignored = not_a_setting(config)
    return tuple(sorted((k, str(v)) for k, v in config.items() if k not in ignored))


def names_field(setting_pairs: dict, field: str) -> bool:
    """Whether a legend names ``field`` of a setting: a field it lacks is 'unset' (a run of an older
    version), unless ``not_a_setting`` left it out."""
    return field in setting_pairs or field not in not_a_setting(setting_pairs)


def group_runs(run_dirs: list[str]) -> dict[str, list[str]]:
    """Run directories grouped by their ``setting``, without seed, logdir and output paths; keyed by label.

    Groups whose paper label is the same (two baselines with different learning rates, say) get the
    settings in which they differ appended, so that no curve hides another.
    """
    groups: dict[tuple, list[str]] = {}
    names: dict[tuple, str] = {}
    for d in run_dirs:
        config = read_config(d)
        key = setting(config)
        groups.setdefault(key, []).append(d)
        names[key] = label(config)  # the panel's title names the env
    keys_by_name: dict[str, list[tuple]] = {}
    for key in groups:
        keys_by_name.setdefault(names[key], []).append(key)
    for keys in keys_by_name.values():
        settings = [dict(key) for key in keys]
        fields = {field for s in settings for field in s}  # runs of older versions may lack a field
        differing = sorted(f for f in fields if len({s.get(f, "unset") for s in settings if names_field(s, f)}) > 1)
        for key, s in zip(keys, settings, strict=True):
            shown = [f for f in differing if names_field(s, f)]
            if shown:
                names[key] += ", " + ", ".join(f"{f} {s.get(f, 'unset')}" for f in shown)
    return {names[k]: v for k, v in groups.items()}


def curve(run_dirs: list[str], window: int, points: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Mean and std over seeds of the running mean, on a common grid of env steps, up to where the shortest
    run ends. -> (x, mean, std, whether a longer run was cut there)."""
    runs = [read_monitor(d) for d in run_dirs]
    if not all(len(steps) for steps, _ in runs):
        raise RunDirError(
            f"no finished episodes in {[d for d, (s, _) in zip(run_dirs, runs, strict=True) if not len(s)]}"
        )
    x = np.linspace(max(s[0] for s, _ in runs), min(s[-1] for s, _ in runs), points)  # where every seed has data
    ys = []
    for steps, returns in runs:
        rm = running_mean(returns, window)
        idx = np.searchsorted(steps, x, side="right") - 1
        ys.append(np.where(idx >= 0, rm[np.maximum(idx, 0)], np.nan))
    ys = np.array(ys)
    return x, np.nanmean(ys, axis=0), np.nanstd(ys, axis=0), max(s[-1] for s, _ in runs) > x[-1]


LEGEND_FONTSIZE = 7
# How far under the axes the legend starts: below the tick labels, the x label and its offset text (points).
LEGEND_OFFSET_POINTS = 40
# Figure height the legend under a panel needs: its frame and padding, then one line per curve (inches).
LEGEND_FRAME_INCHES = 0.3
LEGEND_INCHES_PER_CURVE = 0.15


def draw_curves(ax, groups: dict[str, list[str]], window: int) -> list[str]:
    """One curve per group (mean over its seeds, band of one standard deviation) on ``ax``. -> the labels.

    The legend goes under the panel, below the x label, so that it never covers a curve.
    """
    from matplotlib.transforms import ScaledTranslation

    for name, dirs in groups.items():
        x, mean, std, cut = curve(dirs, window)
        note = seeds_note(dirs) + (f", cut at {x[-1]:,.0f} steps where its shortest run ends" if cut else "")
        (line,) = ax.plot(x, mean, label=f"{name} ({note})")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("Steps")
    below_x_label = ax.transAxes + ScaledTranslation(0, -LEGEND_OFFSET_POINTS / 72, ax.figure.dpi_scale_trans)
    ax.legend(fontsize=LEGEND_FONTSIZE, loc="upper center", bbox_to_anchor=(0.5, 0), bbox_transform=below_x_label)
    return list(groups)


def seeds_note(run_dirs: list[str]) -> str:
    """How many runs a curve averages, counting seeds once: 'seed 3', '3 seeds', '3 runs of seeds 1, 3'."""
    seeds = [read_config(d)["seed"] for d in run_dirs]
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    if len(set(seeds)) == len(seeds):
        return f"{len(seeds)} seeds"
    return f"{len(seeds)} runs of seeds {', '.join(str(s) for s in sorted(set(seeds)))}"


def legend_inches(panels: list[dict[str, list[str]]]) -> float:
    """Figure height to add for the tallest legend among ``panels`` (one dict of groups per panel)."""
    return LEGEND_FRAME_INCHES + LEGEND_INCHES_PER_CURVE * max(len(groups) for groups in panels)


def unwritable(path: str, probe: str | None = None) -> str | None:
    """Why the temporary file written before ``path`` (``probe``; by default ``via_temporary``'s name) cannot be made
    (its folder missing, read-only or full, the name too long), or None if it can; the probe is removed at once."""
    probe = probe or f"{os.path.abspath(path)}.tmp{os.getpid()}{os.path.splitext(path)[1]}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))  # never opens a file already there
        os.remove(probe)
    except FileExistsError:
        return None
    except OSError as e:
        return e.strerror or str(e)
    return None


@contextlib.contextmanager
def via_temporary(path: str):
    """A temporary name beside ``path``, with its extension (which picks the image format), to write to; renamed
    over ``path`` when the block ends without an error, removed otherwise (a full disk leaves no partial file)."""
    tmp = f"{path}.tmp{os.getpid()}{os.path.splitext(path)[1]}"
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_figure(fig, out: str) -> None:
    """Write ``fig`` to ``out`` (format from the extension) via a temporary file and a rename; closes it."""
    import matplotlib.pyplot as plt

    try:
        with via_temporary(out) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


PANELS_PER_ROW = 3


def plot_runs(run_dirs: list[str], out: str, window: int = 100) -> list[list[str]]:
    """Learning curves of ``run_dirs`` written to ``out``: one panel per env, in the order the runs come,
    ``PANELS_PER_ROW`` to a row, one curve per setting (seeds averaged). -> the legend labels of each panel.
    """
    by_env: dict[str, list[str]] = {}
    for d in run_dirs:
        by_env.setdefault(read_config(d)["env"], []).append(d)
    panels = {env: group_runs(dirs) for env, dirs in by_env.items()}
    cols = min(len(panels), PANELS_PER_ROW)
    rows = -(-len(panels) // cols)
    size = (1.5 + 5.5 * cols, (4.5 + legend_inches(list(panels.values()))) * rows)
    fig, axes = pyplot().subplots(rows, cols, figsize=size, squeeze=False)
    labels = []
    for i, (env, groups) in enumerate(panels.items()):
        ax = axes[i // cols][i % cols]
        labels.append(draw_curves(ax, groups, window))
        ax.set_title(env)
        if i % cols == 0:
            ax.set_ylabel(f"Return (running mean of {window} episodes)")
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    single = all(len(dirs) == 1 for groups in panels.values() for dirs in groups.values())
    fig.suptitle("One run per curve" if single else "Mean over seeds, band: one standard deviation", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)
    return labels


def table2_panels(env_dir: str, env: str) -> list[tuple[str, dict[str, list[str]]]]:
    """The three panels of one Table II row: (title, {legend label: run dirs}) from a sweep's env folder."""
    g = TABLE2_GRIDS[TABLE2_ENVS[env][0]]
    runs = sorted(os.path.join(env_dir, d) for d in os.listdir(env_dir) if os.path.isdir(os.path.join(env_dir, d)))
    if not runs:
        raise RunDirError(f"{env_dir}: no run directories")
    panels: list[tuple[str, dict[str, list[str]]]] = [
        (f"(A) buffer size, sample size {g['sample']}", {}),
        (f"(B) sample size, buffer size {g['buffer']}", {}),
        (f"(C) buffer {g['buffer']}, sample {g['sample']}", {}),
    ]
    for d in runs:
        c = read_config(d)
        if c["buffer"] == 0:
            for _, groups in panels:
                groups.setdefault("Baseline", []).append(d)
            continue
        prioritized = bool(c.get("prioritized"))
        if c["sample"] == g["sample"] and not prioritized:
            panels[0][1].setdefault(f"Buffer size {c['buffer']}", []).append(d)
        if c["buffer"] == g["buffer"] and not prioritized:
            panels[1][1].setdefault(f"Sample size {c['sample']}", []).append(d)
        if c["buffer"] == g["buffer"] and c["sample"] == g["sample"]:
            panels[2][1].setdefault("Prioritized" if prioritized else "Non-prioritized", []).append(d)
    return [(title, dict(sorted(groups.items(), key=legend_order))) for title, groups in panels]


def legend_order(item: tuple[str, list[str]]) -> tuple[int, str]:
    """Baseline first, then sizes in numeric order ("Buffer size 5" before "Buffer size 20")."""
    name = item[0]
    if name == "Baseline":
        return (-1, name)
    size = name.rsplit(" ", 1)[-1]
    return (int(size), name) if size.isdigit() else (0, name)


def plot_table2(sweep_dir: str, out: str, window: int = 100, envs: list[str] | None = None) -> list[list[str]]:
    """The Table II grid: a row per environment of ``sweep_dir`` (or of ``envs`` alone), columns (A), (B), (C).

    -> the legend labels of each panel, row by row.
    """
    if not os.path.isdir(sweep_dir):
        raise RunDirError(f"{sweep_dir}: not a directory (give the --out of a sweep.py --table2 run)")
    found = [e for e in TABLE2_ENVS if os.path.isdir(os.path.join(sweep_dir, e))]
    if not found:
        raise RunDirError(f"{sweep_dir}: no environment folders ({', '.join(TABLE2_ENVS)})")
    missing = [e for e in envs or [] if e not in found]
    if missing:
        raise RunDirError(f"{sweep_dir}: no folder for {', '.join(missing)} (it has {', '.join(found)})")
    envs = [e for e in found if e in envs] if envs else found
    rows = [table2_panels(os.path.join(sweep_dir, env), env) for env in envs]
    row_inches = 3.6 + max(legend_inches([groups for _, groups in row]) for row in rows)
    fig, axes = pyplot().subplots(len(envs), 3, figsize=(15, row_inches * len(envs)), squeeze=False)
    labels = []
    for row_axes, env, row in zip(axes, envs, rows, strict=True):
        for ax, (title, groups) in zip(row_axes, row, strict=True):
            labels.append(draw_curves(ax, groups, window))
            ax.set_title(f"{env} {title}", fontsize=9)
            ax.set_ylabel("Return")
    fig.suptitle(f"Table II: running mean of {window} episodes; mean over seeds, band: one standard deviation")
    fig.tight_layout()
    save_figure(fig, out)
    return labels


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Learning curves (the paper's Sec. III-C metric) of a2cer.py runs.")
    parser.error = lambda message: parser.exit(2, f"plots.py: error: {message} (see --help)\n")  # one line
    parser.add_argument("runs", nargs="*", help="run directories (each with monitor.csv and config.json)")
    parser.add_argument("--table2", metavar="SWEEP_DIR", help="plot the Table II grid of a sweep.py --table2 run")
    parser.add_argument(
        "-o",
        "--out",
        help="figure file: .png, .svg or .pdf (default: curves.png in the runs' common folder, "
        "table2.png in SWEEP_DIR)",
    )
    parser.add_argument("--envs", nargs="+", help="with --table2: these environments only (default: all it has)")
    parser.add_argument("--window", type=int, default=100, help="running-average window in episodes")
    parser.add_argument(
        "--at", nargs="+", type=int, metavar="STEP",
        help="print a table of each run's running mean at these env steps instead of plotting",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.envs and not args.table2:
        parser.error("--envs goes with --table2")
    if args.at and (args.table2 or args.out):
        parser.error("--at prints a table of run directories: no --table2, no --out")
    if args.window < 1:
        parser.error(f"--window takes a positive number of episodes, got {args.window}")
    if args.at and min(args.at) <= 0:
        parser.error(f"--at takes positive env steps, got {min(args.at)}")
    if bool(args.runs) == bool(args.table2):
        parser.error("give run directories or --table2 SWEEP_DIR (one of the two)")
    if args.out is not None:  # checked before a figure is drawn
        if os.path.splitext(args.out)[1].lower() not in (".png", ".pdf", ".svg", ".jpg"):
            parser.error(f"-o {args.out}: give a .png, .pdf, .svg or .jpg file")
        if not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
            parser.error(f"-o {args.out}: its folder does not exist")
        if os.path.isdir(args.out):
            parser.error(f"-o {args.out} is a folder: name a file in it")
    if args.out is None:  # beside the runs, never in the current folder
        folder = args.table2 or os.path.commonpath([os.path.abspath(r) for r in args.runs])
        args.out = os.path.join(os.path.relpath(folder), "table2.png" if args.table2 else "curves.png")
    folder_there = os.path.isdir(os.path.dirname(os.path.abspath(args.out)))  # else: a run folder not found, below
    if not args.at and folder_there and (why := unwritable(args.out)) is not None:  # before a figure is drawn
        parser.error(f"cannot write {args.out} ({why}): give -o a file in another folder")
    try:
        if args.at:
            print(table_at(args.runs, args.at, args.window))
            return 0
        if args.table2:
            plot_table2(args.table2, args.out, args.window, args.envs)
        else:
            plot_runs(args.runs, args.out, args.window)
    except RunDirError as e:
        print(f"plots.py: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk: no partial figure is left (via_temporary)
        print(f"plots.py: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
