"""The project's layout (issue: legibility) and the refactor that made it.

a2cer.py is the file read beside Algorithm 1; the rest lives in modules below it. The refactor moved
code without changing a number: ``test_the_move_changed_no_array`` trains the same short runs with the
code of the commit before the move and with this code, and compares every array of their model.npz.
"""

import ast
import glob
import os
import re
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEFORE_THE_MOVE = "e9e45287f3331b3a6e1fc1c9c8f2b00e1a2144f6"  # the last commit with everything in a2cer.py

# Short runs of each path through the update: baseline, replay, replay + V-trace, and MuJoCo (GAE,
# observation normalisation, Gaussian policy, linear lr schedule).
OLD_CARTPOLE = ["--lr-schedule", "constant", "--no-rms-tf-like"]  # the CartPole preset before the headline change
SAME_ARRAY_RUNS = {
    "baseline": ["--env", "CartPole-v1", "--buffer", "0", "--total-steps", "2000", "--seed", "3", *OLD_CARTPOLE],
    "replay": ["--env", "CartPole-v1", "--buffer", "4", "--sample", "2", "--total-steps", "2000", "--seed", "3",
               *OLD_CARTPOLE],
    "vtrace": ["--env", "CartPole-v1", "--buffer", "4", "--sample", "2", "--correction", "vtrace",
               "--total-steps", "2000", "--seed", "3", *OLD_CARTPOLE],
    # without reward scaling, whose statistics leave out autoreset rows since (a deliberate change)
    "halfcheetah": ["--env", "HalfCheetah-v5", "--buffer", "0", "--total-steps", "600", "--seed", "2",
                    "--no-norm-reward"],
}  # fmt: skip


def model_arrays(code_dir: str, flags: list[str], logdir: str) -> dict[str, np.ndarray]:
    """Train ``a2cer.py`` of ``code_dir`` with ``flags``; -> the arrays of its model.npz but the stored
    config (which holds the run's own paths) and wall seconds."""
    cmd = [sys.executable, os.path.join(code_dir, "a2cer.py"), *flags, "--logdir", logdir, "--quiet"]
    out = subprocess.run(cmd, cwd=os.path.dirname(logdir), capture_output=True, text=True, timeout=300)  # not the repo
    assert out.returncode == 0, out.stderr
    with np.load(os.path.join(logdir, "model.npz")) as data:
        return {k: data[k] for k in data.files if k not in ("config", "seconds")}


def test_the_move_changed_no_array(tmp_path):
    old = tmp_path / "before"
    old.mkdir()
    archive = subprocess.run(["git", "-C", ROOT, "archive", BEFORE_THE_MOVE], capture_output=True)
    if archive.returncode != 0:
        pytest.skip(f"needs the git history with {BEFORE_THE_MOVE[:7]}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
    for name, flags in SAME_ARRAY_RUNS.items():
        before = model_arrays(str(old), flags, str(tmp_path / f"{name}_before"))
        after = model_arrays(ROOT, flags, str(tmp_path / f"{name}_after"))
        assert sorted(before) == sorted(after), name
        for key in before:
            np.testing.assert_array_equal(after[key], before[key], err_msg=f"{name}: {key}")


def imports_of(path: str) -> set[str]:
    """The top-level modules a file imports."""
    names = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


PROJECT = sorted(f[:-3] for f in os.listdir(ROOT) if f.endswith(".py"))


def test_module_sizes():
    lines = {m: sum(1 for _ in open(os.path.join(ROOT, m + ".py"))) for m in PROJECT}
    assert lines["a2cer"] <= 500, lines
    assert max(lines.values()) <= 600, lines


def test_imports_form_no_cycle_and_lower_modules_never_import_a2cer():
    graph = {m: imports_of(os.path.join(ROOT, m + ".py")) & set(PROJECT) for m in PROJECT}
    for lower in ("nets", "envs", "replay", "runs", "lock", "cli", "evaluation"):
        assert "a2cer" not in graph[lower], lower
    assert not graph["plots"] & {"a2cer", "nets", "envs", "replay", "runs", "lock", "cli", "evaluation"}

    def reaches(start: str, goal: str, seen: set) -> bool:
        return any(n == goal or (n not in seen and reaches(n, goal, seen | {n})) for n in graph[start])

    assert [m for m in PROJECT if reaches(m, m, set())] == []


def test_help_groups_in_the_papers_order_with_each_default_once():
    out = subprocess.run([sys.executable, os.path.join(ROOT, "a2cer.py"), "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    text = out.stdout
    titles = ["Algorithm 1: the A2C loop:", "replay (Sec. III-B):", "networks and optimiser:", "environment:",
              "run outputs and checkpoints:", "evaluation:"]  # fmt: skip
    positions = [text.index("\n" + t) for t in titles]
    assert positions == sorted(positions)
    assert "(default: 64 64)" in text and "(64, 64)" not in text
    flat = " ".join(text.split())  # argparse wraps help text
    assert "--buffer BUFFER Replay buffer size" in flat
    for line in flat.split(" --"):
        assert line.count("(default:") <= 1, line
    assert "Hopper-v5" in text and "--lr-schedule linear" in text  # the presets, as flags


def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_docs_link_only_what_exists_and_the_readme_stays_a_guide():
    docs = [os.path.join(ROOT, "README.md")] + glob.glob(os.path.join(ROOT, "docs", "*.md"))
    assert sum(1 for _ in open(docs[0])) <= 300
    for doc in docs:
        text = open(doc).read()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if target.startswith(("http://", "https://")):
                continue
            path, _, anchor = target.partition("#")
            file = os.path.normpath(os.path.join(os.path.dirname(doc), path)) if path else doc
            assert os.path.exists(file), f"{doc} links {target}, which does not exist"
            if anchor:
                headings = re.findall(r"^#+ (.+)$", open(file).read(), flags=re.M)
                assert anchor in {slug(h) for h in headings}, f"{doc} links {target}: no such heading"
