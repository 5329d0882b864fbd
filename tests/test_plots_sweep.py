"""plots.py (the Sec. III-C metric, learning curves, the Table II grid) and sweep.py (resume, Ray)."""

import dataclasses
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import warnings

import numpy as np
import pytest

import a2cer
import cli
import plots
import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def fake_run(path, rows, **config):
    """A run folder with a hand-made monitor.csv (rows of r, l, t, thread, step) and config.json."""
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "monitor.csv"), "w") as f:
        f.write('#{"t_start": 0, "env_id": "CartPole-v1"}\nr,l,t,thread,step\n')
        f.writelines(",".join(str(x) for x in row) + "\n" for row in rows)
    full = {**dataclasses.asdict(a2cer.Config()), **config, "logdir": str(path)}
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump({"config": full}, f)
    return str(path)


def test_metric_sorts_all_threads_by_time_then_averages(tmp_path):
    # Thread 1's episodes end at steps 20 and 40, thread 0's at 30 and 10, written out of order.
    run = fake_run(tmp_path / "r", [(4, 4, 0.1, 1, 20), (1, 1, 0.1, 0, 30), (2, 2, 0.1, 1, 40), (8, 8, 0.1, 0, 10)])
    steps, returns = plots.read_monitor(run)
    np.testing.assert_array_equal(steps, [10, 20, 30, 40])
    np.testing.assert_array_equal(returns, [8, 4, 1, 2])
    np.testing.assert_allclose(plots.running_mean(returns, window=2), [8, 6, 2.5, 1.5])
    np.testing.assert_allclose(plots.running_mean(returns, window=100), [8, 6, 13 / 3, 15 / 4])
    assert plots.steps_to_threshold(steps, returns, 5.0, window=2) == 20  # (8 + 4) / 2, the first full window
    assert plots.steps_to_threshold(steps, returns, 7.0, window=2) is None  # 8 alone is not a full window


def test_running_mean_at_a_step_counts_the_episodes_ended_by_then_and_marks_steps_not_trained(tmp_path, capsys):
    run = fake_run(tmp_path / "r", [(2, 1, 0, 0, 10), (4, 1, 0, 0, 20), (9, 1, 0, 0, 30)], seed=7)
    steps, returns = plots.read_monitor(run)
    assert plots.running_mean_at(steps, returns, 9, window=2) is None  # no episode had ended
    assert plots.running_mean_at(steps, returns, 20, window=2) == 3.0  # the episode ending at step 20 counts
    assert plots.running_mean_at(steps, returns, 29, window=2) == 3.0
    assert plots.running_mean_at(steps, returns, 30, window=2) == 6.5  # (4 + 9) / 2: the window slides
    assert plots.main([run, "--at", "20", "30", "40", "--window", "2"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == f"| {run} | CartPole-v1 | 7 | 3.0 | 6.5 | - |"  # not yet at 40
    with open(os.path.join(run, "summary.json"), "w") as f:
        json.dump({"steps": 40}, f)  # a finished run trained to 40 steps, after its last episode
    assert plots.main([run, "--at", "5", "40"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == f"| {run} | CartPole-v1 | 7 | none | 5.0 |"  # none ended by 5
    with open(os.path.join(run, "summary.json"), "w") as f:
        json.dump({"steps": 20}, f)  # an earlier part's summary, the later part killed: its episodes still count
    assert plots.main([run, "--at", "30"]) == 0
    assert capsys.readouterr().out.splitlines()[2] == f"| {run} | CartPole-v1 | 7 | 5.0 |"


def test_a_run_without_finished_episodes_reads_as_empty_without_a_warning(tmp_path, capsys):
    run = fake_run(tmp_path / "r", [])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # np.loadtxt warns on no rows
        steps, returns = plots.read_monitor(run)
    assert steps.shape == returns.shape == (0,)
    assert plots.main([run, "-o", str(tmp_path / "f.png")]) == 2
    assert capsys.readouterr().err.startswith("plots.py: error: no finished episodes")


def test_each_preset_trains_its_table2_budget_by_default():
    for env, (_, budget, _) in plots.TABLE2_ENVS.items():  # sweep.py --table2's default --total-steps
        assert a2cer.resolve(a2cer.preset_config(env)).total_steps == budget, env


def test_ties_keep_the_file_order(tmp_path):
    run = fake_run(tmp_path / "r", [(5, 5, 0, 0, 16), (7, 7, 0, 3, 16)])
    assert list(plots.read_monitor(run)[1]) == [5, 7]


def test_missing_and_malformed_runs_name_the_folder(tmp_path):
    with pytest.raises(plots.RunDirError, match=re.escape(str(tmp_path / "nothing")) + ": no such folder"):
        plots.read_monitor(str(tmp_path / "nothing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(plots.RunDirError, match=re.escape(str(tmp_path / "empty")) + " is not an a2cer.py run"):
        plots.read_monitor(str(tmp_path / "empty"))
    sweep = tmp_path / "sweep"  # a sweep's --out: its runs are named, two levels down
    for seed in (1, 2):
        fake_run(sweep / "CartPole-v1" / f"buffer_0__seed{seed}", [(5, 5, 0, 0, 16)])
    runs_below = f"{sweep}/CartPole-v1/buffer_0__seed1 {sweep}/CartPole-v1/buffer_0__seed2"
    with pytest.raises(plots.RunDirError, match=re.escape(f"(no config.json); the runs in it: {runs_below}")):
        plots.read_config(str(sweep))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "monitor.csv").write_text("r,l\n1,2\n")
    with pytest.raises(plots.RunDirError, match=re.escape(str(bad)) + ": malformed monitor.csv"):
        plots.read_monitor(str(bad))
    (bad / "monitor.csv").write_text("#{}\nr,l,t,thread,step\n1,2,x,0,5\n")
    with pytest.raises(plots.RunDirError, match="malformed monitor.csv"):
        plots.read_monitor(str(bad))
    assert plots.main([str(tmp_path / "nothing"), "-o", str(tmp_path / "f.png")]) == 2


def test_without_out_the_figure_goes_beside_the_runs_not_into_the_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rows = [(i, 10, 0, 0, 10 * (i + 1)) for i in range(5)]
    one = fake_run(tmp_path / "runs" / "a__seed1", rows)
    fake_run(tmp_path / "runs" / "b__seed1", rows, buffer=2, sample=1)
    assert plots.main([one]) == 0
    assert plots.main(["runs/a__seed1", "runs/b__seed1"]) == 0
    assert sorted(os.listdir(tmp_path)) == ["runs"]
    assert (tmp_path / "runs" / "a__seed1" / "curves.png").stat().st_size > 0
    assert (tmp_path / "runs" / "curves.png").stat().st_size > 0


def test_a_curve_counts_distinct_seeds_and_says_where_it_is_cut(tmp_path):
    def run(name, seed, n):
        return fake_run(tmp_path / name, [(10, 10, 0, 0, 100 * (i + 1)) for i in range(n)], seed=seed)

    dirs = [run("a", 1, 150), run("a-again", 1, 150), run("c", 3, 300)]  # seed 1 twice, seed 3 longer
    fig = plots.pyplot().figure()
    ax = fig.add_subplot()
    plots.draw_curves(ax, plots.group_runs(dirs), window=100)
    (text,) = [t.get_text() for t in ax.get_legend().get_texts()]
    assert text == "Baseline (3 runs of seeds 1, 3, cut at 15,000 steps where its shortest run ends)"
    plots.pyplot().close(fig)


def test_single_runs_are_titled_as_such_and_the_axis_says_return(tmp_path, monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, out: figures.append(fig))
    rows = [(10, 10, 0, 0, 100 * (i + 1)) for i in range(150)]
    plots.plot_runs([fake_run(tmp_path / "one", rows, seed=2)], "unused.png")
    plots.plot_runs(synthetic_seeds(tmp_path, "two", 2, 10, buffer=0, sample=0), "unused.png")
    assert [f._suptitle.get_text() for f in figures] == [
        "One run per curve",
        "Mean over seeds, band: one standard deviation",
    ]
    assert figures[0].axes[0].get_ylabel() == "Return (running mean of 100 episodes)"


def synthetic_seeds(root, name, n_seeds, level, **config):
    rng = np.random.default_rng(level)
    dirs = []
    for seed in range(1, n_seeds + 1):
        rows = [(level + rng.normal(), 10, 0, i % 4, 100 * (i + 1)) for i in range(150)]
        dirs.append(fake_run(root / f"{name}__seed{seed}", rows, seed=seed, **config))
    return dirs


@pytest.mark.parametrize("ext", ["png", "svg", "pdf"])
def test_curves_group_seeds_into_one_labelled_curve(tmp_path, ext):
    dirs = synthetic_seeds(tmp_path, "base", 3, 20, buffer=0, sample=0)
    dirs += synthetic_seeds(tmp_path, "replay", 2, 40, buffer=20, sample=5, prioritized=True)
    out = tmp_path / f"fig.{ext}"
    labels = plots.plot_runs(dirs, str(out))
    assert labels == [["Baseline", "Buffer size 20, sample size 5, prioritized"]]
    assert out.stat().st_size > 1000


def test_curves_of_several_envs_get_one_panel_each(tmp_path):
    dirs = synthetic_seeds(tmp_path, "hop", 2, 900, env="Hopper-v5", buffer=0, sample=0)
    dirs += synthetic_seeds(tmp_path, "cheetah", 2, 1500, env="HalfCheetah-v5", buffer=0, sample=0)
    dirs += synthetic_seeds(tmp_path, "hop-replay", 2, 950, env="Hopper-v5", buffer=5, sample=2)
    labels = plots.plot_runs(dirs, str(tmp_path / "fig.png"))
    assert labels == [
        ["Baseline", "Buffer size 5, sample size 2"],
        ["Baseline"],
    ]


def test_more_envs_than_a_row_holds_wrap_onto_a_second_row(tmp_path):
    from matplotlib.image import imread

    envs = ["CartPole-v1", "MountainCar-v0", "Hopper-v5", "HalfCheetah-v5"]
    dirs = [d for i, env in enumerate(envs) for d in synthetic_seeds(tmp_path, env, 1, 10 + i, env=env)]
    plots.plot_runs(dirs[:3], str(tmp_path / "three.png"))
    labels = plots.plot_runs(dirs, str(tmp_path / "four.png"))
    assert len(labels) == 4
    three, four = imread(tmp_path / "three.png").shape, imread(tmp_path / "four.png").shape
    assert four[1] == three[1] and four[0] > 1.8 * three[0]  # as wide as a full row, two rows high


def test_settings_with_the_same_label_keep_their_own_curves(tmp_path):
    dirs = synthetic_seeds(tmp_path, "slow", 2, 10, buffer=0, sample=0)
    dirs += synthetic_seeds(tmp_path, "fast", 1, 30, buffer=0, sample=0, lr=0.002, lr_schedule="linear")
    groups = plots.group_runs(dirs)
    assert sorted(groups) == [
        "Baseline, lr 0.0007, lr_schedule constant",
        "Baseline, lr 0.002, lr_schedule linear",
    ]
    assert [len(v) for v in groups.values()] == [2, 1]
    labels = plots.plot_runs(dirs, str(tmp_path / "fig.png"))
    assert len(labels[0]) == 2


def test_run_length_splits_a_setting_only_under_a_decaying_lr(tmp_path):
    dirs = synthetic_seeds(tmp_path, "const", 1, 10, buffer=0, sample=0, total_steps=1000)
    dirs += synthetic_seeds(tmp_path, "const-resumed", 1, 12, buffer=0, sample=0, total_steps=3000)
    assert list(plots.group_runs(dirs).values()) == [dirs]  # a constant lr: the same setting, run longer
    decayed = [
        synthetic_seeds(tmp_path, f"linear{n}", 1, 10, buffer=0, sample=0, lr_schedule="linear", total_steps=n)[0]
        for n in (1000, 3000)
    ]
    assert sorted(plots.group_runs(decayed)) == [
        "Baseline, total_steps 1000",
        "Baseline, total_steps 3000",
    ]
    assert sorted(plots.group_runs(dirs + decayed)) == [  # the constant curve is not labelled with a length
        "Baseline, lr_schedule constant",
        "Baseline, lr_schedule linear, total_steps 1000",
        "Baseline, lr_schedule linear, total_steps 3000",
    ]


def drawn_figure(monkeypatch, plot, *args):
    """Call ``plot(*args)`` and return the figure it would have saved, drawn, instead of writing it."""
    saved = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, out: saved.append(fig))
    plot(*args)
    (fig,) = saved
    fig.canvas.draw()
    return fig


def assert_legends_clear_the_panels(fig):
    """Each panel's legend lies under its x label, inside the figure, and off every panel."""
    renderer = fig.canvas.get_renderer()
    figure_box = fig.bbox
    for ax in fig.axes:
        legend = ax.get_legend().get_window_extent(renderer)
        assert legend.y1 <= ax.xaxis.label.get_window_extent(renderer).y0
        assert figure_box.x0 <= legend.x0 and legend.x1 <= figure_box.x1
        assert figure_box.y0 <= legend.y0 and legend.y1 <= figure_box.y1
        assert not any(legend.overlaps(other.get_window_extent(renderer)) for other in fig.axes)


def test_legends_never_cover_a_curve(tmp_path, monkeypatch):
    dirs = [synthetic_seeds(tmp_path, f"lr{i}", 1, i, buffer=0, sample=0, lr=1e-4 * i)[0] for i in range(1, 10)]
    dirs += synthetic_seeds(tmp_path, "hop", 2, 900, env="Hopper-v5", buffer=0, sample=0)
    fig = drawn_figure(monkeypatch, plots.plot_runs, dirs, "fig.png")
    assert [len(ax.get_legend().get_texts()) for ax in fig.axes] == [9, 1]
    assert fig.axes[1].get_legend().get_texts()[0].get_text() == "Baseline (2 seeds)"
    assert fig.axes[0].get_legend().get_texts()[0].get_text() == "Baseline, lr 0.0001 (seed 1)"
    assert_legends_clear_the_panels(fig)
    env_dir = tmp_path / "sweep" / "Hopper-v5"
    for b in (0, 2, 5, 10):
        synthetic_seeds(env_dir, f"b{b}", 1, 900 + b, env="Hopper-v5", buffer=b, sample=min(b, 2))
    assert_legends_clear_the_panels(drawn_figure(monkeypatch, plots.plot_table2, str(tmp_path / "sweep"), "t2.png"))


def test_same_label_runs_of_an_older_version_without_a_field_still_plot(tmp_path):
    dirs = synthetic_seeds(tmp_path, "new", 1, 10, buffer=0, sample=0)
    old = synthetic_seeds(tmp_path, "old", 1, 20, buffer=0, sample=0)[0]
    with open(os.path.join(old, "config.json")) as f:
        config = json.load(f)
    del config["config"]["correction"]  # a field added after this run was made
    with open(os.path.join(old, "config.json"), "w") as f:
        json.dump(config, f)
    assert sorted(plots.group_runs([*dirs, old])) == [
        "Baseline, correction none",
        "Baseline, correction unset",
    ]


def test_table2_grid_has_three_panels_per_env(tmp_path):
    env_dir = tmp_path / "sweep" / "CartPole-v1"
    synthetic_seeds(env_dir, "b0", 2, 10, buffer=0, sample=0)
    for b in (5, 20):
        synthetic_seeds(env_dir, f"b{b}", 2, 10 + b, buffer=b, sample=5)
    synthetic_seeds(env_dir, "b20s10", 2, 35, buffer=20, sample=10)
    synthetic_seeds(env_dir, "b20p", 2, 45, buffer=20, sample=5, prioritized=True)
    out = tmp_path / "t2.png"
    labels = plots.plot_table2(str(tmp_path / "sweep"), str(out))
    assert labels == [
        ["Baseline", "Buffer size 5", "Buffer size 20"],
        ["Baseline", "Sample size 5", "Sample size 10"],
        ["Baseline", "Non-prioritized", "Prioritized"],
    ]
    assert out.stat().st_size > 1000
    assert plots.main(["--table2", str(tmp_path / "empty"), "-o", str(out)]) == 2


def test_table2_envs_picks_rows_and_names_a_missing_one(tmp_path, capsys):
    for env in ("CartPole-v1", "MountainCar-v0"):
        synthetic_seeds(tmp_path / "sweep" / env, "b0", 2, 10, buffer=0, sample=0)
        synthetic_seeds(tmp_path / "sweep" / env, "b5", 2, 15, buffer=5, sample=5)
    both = plots.plot_table2(str(tmp_path / "sweep"), str(tmp_path / "both.png"))
    one = plots.plot_table2(str(tmp_path / "sweep"), str(tmp_path / "one.png"), envs=["MountainCar-v0"])
    assert len(both) == 6 and len(one) == 3  # three panels per env row
    sweep_dir = str(tmp_path / "sweep")
    assert plots.main(["--table2", sweep_dir, "--envs", "Hopper-v5", "-o", str(tmp_path / "x.png")]) == 2
    assert "no folder for Hopper-v5 (it has CartPole-v1, MountainCar-v0)" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_table2_settings_follow_the_paper():
    classic = plots.table2_settings("CartPole-v1")
    assert classic[0] == "--buffer 0"
    assert [s for s in classic if s.endswith("--sample 5") and "--buffer 0" not in s] == [
        f"--buffer {b} --sample 5" for b in (5, 10, 20, 50, 100)
    ]
    assert "--buffer 20 --sample 10" in classic and "--buffer 20 --sample 20" in classic
    assert "--buffer 20 --sample 5 --prioritized" in classic and len(classic) == len(set(classic)) == 9
    mujoco = plots.table2_settings("Hopper-v5")
    assert mujoco == [
        "--buffer 0",
        "--buffer 2 --sample 2",
        "--buffer 5 --sample 2",
        "--buffer 10 --sample 2",
        "--buffer 10 --sample 5",
        "--buffer 10 --sample 2 --prioritized",
    ]
    for env in plots.TABLE2_ENVS:  # every setting is valid for a2cer.py
        for setting in plots.table2_settings(env):
            flags = dict(zip(setting.split()[::2], setting.split()[1::2], strict=False))
            cli.validate(a2cer.Config(env=env, buffer=int(flags["--buffer"]), sample=int(flags.get("--sample", 0))))


def run_sweep(out, capsys, *extra):
    args = ["--out", str(out), "--env", "CartPole-v1", "--setting", "--buffer 0", "--setting", "--buffer 2 --sample 1"]
    rc = sweep.main([*args, "--seeds", "1", "--total-steps", "600", "--threshold", "20", "--workers", "2", *extra])
    return rc, capsys.readouterr().out


def layout(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, files in os.walk(root) for f in files)


def test_sweep_runs_then_resumes_without_rerunning(tmp_path, capsys):
    rc, out = run_sweep(tmp_path / "s", capsys)
    assert rc == 0 and "2 runs to do (0 already finished)" in out
    assert re.search(r"\| `--buffer 2 --sample 1` \| [01]/1 \| ", out)
    run = tmp_path / "s" / "CartPole-v1" / "buffer_2_sample_1__seed1"
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["logdir"] == str(run) and config["buffer"] == 2 and config["total_steps"] == 600
    assert json.loads((run / "summary.json").read_text())["steps"] == 600
    log = (run / "stdout.log").read_text()  # what a2cer.py printed: it was empty, the runs were --quiet
    assert log.startswith("A2CER on CartPole-v1")
    assert re.search(r"^step +600/600 .*\n(done|solved|not solved)", log, re.M)  # the last progress line, the end
    before = {p: os.path.getmtime(tmp_path / "s" / p) for p in layout(tmp_path / "s")}
    rc, out = run_sweep(tmp_path / "s", capsys)
    assert rc == 0 and "0 runs to do (2 already finished)" in out
    assert {p: os.path.getmtime(tmp_path / "s" / p) for p in layout(tmp_path / "s") if p != "summary.md"} == {
        p: t for p, t in before.items() if p != "summary.md"
    }


def test_a_second_sweep_into_the_same_out_keeps_the_summary_rows_of_the_first(tmp_path, capsys):
    run_sweep(tmp_path / "s", capsys)
    other_env = "### Hopper-v5 (threshold 1000.0)\n\n| setting | header |\n|---|---|\n| `--buffer 0` | 1/3 |\n"
    summary = tmp_path / "s" / "summary.md"
    notes = "# My sweep\n\nNotes written by hand above the tables."
    summary.write_text(f"{notes}\n\n{summary.read_text()}\n{other_env}")  # as an earlier sweep of another env leaves it
    args = ["--out", str(tmp_path / "s"), "--env", "CartPole-v1", "--setting", "--buffer 3 --sample 1", "--seeds", "1"]
    assert sweep.main([*args, "--total-steps", "600", "--threshold", "20"]) == 0
    out, kept = capsys.readouterr().out, summary.read_text()
    assert "`--buffer 3 --sample 1`" in out and "`--buffer 0`" not in out  # it prints its own runs
    rows = [line.split(" | ")[0] for line in kept.splitlines() if line.startswith("| `")]
    assert rows == ["| `--buffer 3 --sample 1`", "| `--buffer 0`", "| `--buffer 2 --sample 1`", "| `--buffer 0`"]
    assert kept.startswith(notes + "\n\n### CartPole-v1") and kept.endswith(other_env)


def test_a_sweep_asked_for_more_steps_goes_on_from_the_checkpoints_and_restarts_runs_without_one(tmp_path, capsys):
    rc, _ = run_sweep(tmp_path / "s", capsys)
    assert rc == 0
    base = tmp_path / "s" / "CartPole-v1"
    monitor = base / "buffer_0__seed1" / "monitor.csv"
    lines = monitor.read_text().splitlines(keepends=True)
    first = "".join([*lines[:2], re.sub(r"^([^,]*,[^,]*),[^,]*", r"\1,999.999", lines[2]), *lines[3:]])
    monitor.write_text(first)  # a mark in the first episode's wall time: a new run would not write it
    (base / "buffer_2_sample_1__seed1" / "model.npz").unlink()  # stopped before its first checkpoint
    stale = (base / "buffer_2_sample_1__seed1" / "monitor.csv").read_text()
    rc, out = run_sweep(tmp_path / "s", capsys, "--total-steps", "1200")
    assert rc == 0 and "2 runs to do (0 already finished)" in out
    for run in ("buffer_0__seed1", "buffer_2_sample_1__seed1"):
        assert json.loads((base / run / "summary.json").read_text())["steps"] == 1200
    resumed = monitor.read_text()
    assert resumed.startswith(first) and len(resumed) > len(first)  # the first 600 steps' rows kept, 600 more
    restarted = monitor_without_times(base / "buffer_2_sample_1__seed1")
    assert restarted[0] == [x for i, x in enumerate(stale.splitlines()[2].split(",")) if i != 2]  # from step 0
    assert restarted != [[x for i, x in enumerate(line.split(",")) if i != 2] for line in stale.splitlines()[2:]]


def test_sweep_summary_of_a_sweep_in_progress_runs_nothing(tmp_path, capsys):
    rc, _ = run_sweep(tmp_path / "s", capsys)
    assert rc == 0
    unfinished = tmp_path / "s" / "CartPole-v1" / "buffer_2_sample_1__seed1" / "summary.json"
    unfinished.unlink()
    rc, out = run_sweep(tmp_path / "s", capsys, "--summary")
    assert rc == 0 and "1 runs to do (1 already finished)" in out
    assert "| `--buffer 0` | " in out and "--buffer 2 --sample 1" not in out
    assert not unfinished.exists()  # not run
    with pytest.raises(SystemExit) as e:
        run_sweep(tmp_path / "s", capsys, "--workers", "0")
    assert e.value.code == 2 and "--workers must be at least 1, got 0" in capsys.readouterr().err


def test_sweep_summary_counts_seeds_at_the_end_collapses_and_wall_time(tmp_path):
    """Seed 1 climbs to 100 and stays; seed 2 reaches 100 later, then falls to 20 (collapsed); window 10."""
    climbs = [10.0] * 10 + [100.0] * 30
    falls = [10.0] * 20 + [100.0] * 10 + [20.0] * 10
    jobs = []
    for seed, returns, seconds in ((1, climbs, 30.0), (2, falls, 50.0)):
        run = fake_run(tmp_path / f"s{seed}", [(r, 10, 0.0, 0, 10 * (i + 1)) for i, r in enumerate(returns)])
        with open(os.path.join(run, "summary.json"), "w") as f:
            json.dump({"seconds": seconds}, f)
        jobs.append(sweep.Job("CartPole-v1", "--buffer 0", seed, [], run))
    # seed 1 reaches a full-window mean >= 50 at episode 15 (step 150), seed 2 at episode 25 (step 250)
    row = "| `--buffer 0` | 1/2 | 200 (2 reached) | 60.0 | 20.0 | 1/2 | 40 |"
    assert row in sweep.summarise(jobs, lambda env: 50.0, window=10).splitlines()
    assert (
        sweep.summarise(jobs, lambda env: None, window=10).splitlines()[4]
        == "| `--buffer 0` | - | - | 60.0 | 20.0 | 1/2 | 40 |"
    )
    with open(os.path.join(jobs[1].run_dir, "summary.json"), "w") as f:  # seed 2 resumed from an older checkpoint
        json.dump({"seconds": 5.0, "seconds_total": None}, f)
    assert sweep.summarise(jobs, lambda env: None, window=10).splitlines()[4].endswith("| 1/2 | 30 (1 recorded) |")


def test_wall_time_is_the_whole_run_over_its_resumed_parts(tmp_path):
    for name, summary, wall in (
        ("resumed", {"seconds": 44.0, "seconds_total": 1797.0}, 1797.0),  # the last part alone was 44 s
        ("unrecorded", {"seconds": 44.0, "seconds_total": None}, np.nan),  # resumed from an older checkpoint
        ("older", {"seconds": 30.0}, 30.0),  # a summary written before seconds_total
    ):
        os.makedirs(tmp_path / name)
        (tmp_path / name / "summary.json").write_text(json.dumps(summary))
        np.testing.assert_equal(sweep.wall_seconds(str(tmp_path / name)), wall)


def test_sweep_thresholds_are_the_runs_own():
    thresholds = sweep.threshold(sweep.parse_args(["--out", "o", "--env", "x", "--setting", "", "--total-steps", "1"]))
    assert [thresholds(e) for e in ("MountainCar-v0", "Acrobot-v1", "NoSuchEnv-v0")] == [-120.0, -100.0, None]


def test_collapse_is_half_the_best_or_twice_a_negative_best():
    window = 2
    assert sweep.collapsed(np.array([100.0, 100.0, 40.0, 40.0]), window)
    assert not sweep.collapsed(np.array([100.0, 100.0, 60.0, 60.0]), window)
    assert sweep.collapsed(np.array([-100.0, -100.0, -210.0, -210.0]), window)
    assert not sweep.collapsed(np.array([-100.0, -100.0, -190.0, -190.0]), window)
    assert not sweep.collapsed(np.array([500.0, 1.0, 1.0, 1.0]), 4)  # a lucky first episode is not a best


def test_a_corrected_table2_runs_its_baseline_as_plain_a2c():
    args = sweep.parse_args(["--out", "o", "--table2", "--envs", "CartPole-v1", "--seeds", "1"]
                            + ["--flags", "--correction vtrace --nenvs 4"])  # fmt: skip
    jobs = {job.setting: job.flags for job in sweep.make_jobs(args)}
    assert "--correction" not in jobs["--buffer 0"] and "--nenvs" in jobs["--buffer 0"]
    assert all(flags[flags.index("--correction") + 1] == "vtrace" for s, flags in jobs.items() if s != "--buffer 0")
    for flags in jobs.values():  # every run a2cer.py accepts
        given = cli.parse(a2cer.Config, flags)[0]
        cli.validate(a2cer.preset_config(**given))


def test_sweep_names_keep_signs():
    assert sweep.run_name("--buffer 10 --log-std-init -0.5") == "buffer_10_log-std-init_-0.5"
    assert sweep.run_name("--buffer 10 --log-std-init 0.5") != sweep.run_name("--buffer 10 --log-std-init -0.5")


def monitor_without_times(run):
    lines = (run / "monitor.csv").read_text().splitlines()[2:]
    return [[x for i, x in enumerate(line.split(",")) if i != 2] for line in lines]  # all but t (wall time)


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (requirements-ray.txt)")
def test_sweep_on_ray_gives_the_local_layout_and_numbers(tmp_path, capsys, monkeypatch):
    rc, _ = run_sweep(tmp_path / "local", capsys)
    assert rc == 0
    ray_tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    before = set(os.listdir("/tmp/ray")) if os.path.isdir("/tmp/ray") else set()  # another Ray user's sessions
    monkeypatch.setenv("RAY_TMPDIR", ray_tmp)  # Ray's session folders go here, not into /tmp/ray
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)  # the sweep's own, run as a command
    try:
        rc, _ = run_sweep(tmp_path / "ray", capsys, "--ray", "local")
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # not ray.init's
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert rc == 0
    assert (set(os.listdir("/tmp/ray")) if os.path.isdir("/tmp/ray") else set()) <= before  # none of this sweep's
    assert layout(tmp_path / "local") == layout(tmp_path / "ray")
    for run in ("buffer_0__seed1", "buffer_2_sample_1__seed1"):
        for root in ("local", "ray"):
            cfg = json.loads((tmp_path / root / "CartPole-v1" / run / "config.json").read_text())["config"]
            assert cfg["logdir"] == str(tmp_path / root / "CartPole-v1" / run)
        rows = [monitor_without_times(tmp_path / root / "CartPole-v1" / run) for root in ("local", "ray")]
        assert rows[0] == rows[1]  # same seed, same returns and steps, wherever it ran


def test_the_readme_names_only_functions_that_exist():
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split("## Reading the code beside the paper")[1].split("\n## ")[0]
    pattern = r"`((?:a2cer|nets|envs|replay|plots)\.[A-Za-z_.]+)`"
    names = [n for n in re.findall(pattern, section) if not n.endswith(".py")]
    assert len(names) >= 10
    modules = {m: __import__(m) for m in ("a2cer", "nets", "envs", "replay", "plots")}
    for name in names:
        obj = modules[name.split(".")[0]]
        for part in name.split(".")[1:]:
            assert hasattr(obj, part), f"README names {name}, which does not exist"
            obj = getattr(obj, part)


@pytest.mark.parametrize(
    "setting, message",
    [
        ("--buffr 5", "--setting '--buffr 5': unrecognized arguments: --buffr 5 (see a2cer.py --help)"),
        ("--buffer -3", "--setting '--buffer -3' on CartPole-v1: --buffer must be 0 or more, got -3"),
    ],
)
def test_a_sweep_refuses_a_bad_setting_before_any_run_starts(tmp_path, setting, message):
    # Each run was started in turn: a typo in the last setting was found after the others had trained.
    cmd = [sys.executable, os.path.join(ROOT, "sweep.py"), "--out", str(tmp_path / "sweep"), "--env", "CartPole-v1"]
    cmd += ["--total-steps", "400", "--setting", "--buffer 0", "--setting", setting]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr == f"sweep.py: error: {message}\n", out.stderr
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--setting", "--buffer 0 --save m.npz"], "--setting '--buffer 0 --save m.npz' with --flags: --save is the"),
        (["--flags", "--eval 1 --seed 3"], "--setting '--buffer 0' with --flags: --seed, --eval is the"),
        (["--seeds", "2", "2"], "two runs of the sweep would share {out}/CartPole-v1/buffer_0__seed2: give each seed"),
        (
            ["--out", "{file}/sub"],
            "--out {file}/sub: {file} is not a folder: choose another --out (see --help)",
        ),
    ],
)
def test_a_sweep_refuses_flags_and_folders_that_it_cannot_run_before_any_run_starts(tmp_path, extra, message):
    # --save or --eval in a setting failed every run (or trained them again from scratch at each sweep), a
    # repeated seed ran two jobs in one folder, and an --out under a file was a traceback after "1 runs to do".
    out, file = tmp_path / "sweep", tmp_path / "file"
    file.write_text("")
    cmd = [sys.executable, os.path.join(ROOT, "sweep.py"), "--out", str(out), "--env", "CartPole-v1"]
    cmd += ["--total-steps", "400", "--setting", "--buffer 0", *(a.format(file=file) for a in extra)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == "", (done.stdout, done.stderr)
    assert (
        done.stderr.startswith(f"sweep.py: error: {message.format(out=out, file=file)}")
        and done.stderr.count("\n") == 1
    )
    assert not out.exists()


def test_a_sweep_with_other_flags_refuses_the_folders_of_the_earlier_one(tmp_path):
    # Run folders are named by --setting alone: a second sweep into the same --out with other --flags took the
    # first one's runs as its own finished ones.
    cmd = [sys.executable, os.path.join(ROOT, "sweep.py"), "--out", str(tmp_path / "s"), "--env", "CartPole-v1"]
    cmd += ["--total-steps", "400", "--seeds", "1", "--setting", "--buffer 4 --sample 2", "--workers", "1"]
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=300).returncode == 0
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.startswith("0 runs to do (1 already finished)"), again.stdout
    other = subprocess.run([*cmd, "--flags", "--correction vtrace"], capture_output=True, text=True, timeout=300)
    run = tmp_path / "s" / "CartPole-v1" / "buffer_4_sample_2__seed1"
    assert other.returncode == 2 and other.stderr == (
        f"sweep.py: error: {run} holds a run with other settings (correction none, not vtrace): give another --out\n"
    ), other.stderr


def test_a_stopped_local_sweep_starts_no_queued_run(tmp_path, monkeypatch):
    # Ctrl-C reaches the runs going on (they checkpoint and stop) and the sweep; the queued runs started anyway.
    started = []

    def run_in_place(job):
        started.append(job)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_in_place", run_in_place)
    jobs = [sweep.Job("CartPole-v1", "--buffer 0", seed, [], str(tmp_path / str(seed))) for seed in range(4)]
    with pytest.raises(KeyboardInterrupt):
        list(sweep.run_local(jobs, workers=1))
    assert len(started) == 1


def test_a_sweep_file_that_cannot_be_stored_leaves_no_temporary_file(tmp_path):
    (tmp_path / "run" / "summary.json").mkdir(parents=True)  # a folder in the way: the rename fails
    with pytest.raises(OSError):
        sweep.store(str(tmp_path / "run"), {"config.json": b"{}", "summary.json": b"{}"})
    assert sorted(os.listdir(tmp_path / "run")) == ["config.json", "summary.json"]  # no .tmp left beside them


def test_run_files_edited_by_hand_are_one_line_errors_in_sweep_and_plots(tmp_path, capsys):
    # A binary monitor.csv was an uncaught RunDirError in sweep.py --summary, a summary.json of [] a TypeError, a
    # config.json without buffer or with "config": null a KeyError or TypeError in plots.py.
    run_sweep(tmp_path / "s", capsys)
    base = tmp_path / "s" / "CartPole-v1"
    (base / "buffer_2_sample_1__seed1" / "summary.json").write_text("[]")
    rc, out = run_sweep(tmp_path / "s", capsys, "--summary")
    assert rc == 0 and "1 runs to do (1 already finished)" in out  # not finished: a resume would redo it
    (base / "buffer_0__seed1" / "monitor.csv").write_bytes(b"\xff\xfe")
    args = ["--out", str(tmp_path / "s"), "--env", "CartPole-v1", "--setting", "--buffer 0", "--seeds", "1"]
    rc = sweep.main([*args, "--total-steps", "600", "--summary"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("sweep.py: error: ") and "malformed monitor.csv" in err and err.count("\n") == 1
    run = base / "buffer_2_sample_1__seed1"
    doc = json.loads((run / "config.json").read_text())
    no_buffer = {k: v for k, v in doc["config"].items() if k != "buffer"}
    for config, message in ((None, "has no config block"), (no_buffer, "config.json has no buffer")):
        (run / "config.json").write_text(json.dumps({**doc, "config": config}))
        assert plots.main([str(run), "-o", str(tmp_path / "c.png")]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not (tmp_path / "c.png").exists()
