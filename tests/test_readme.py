"""The README's "Use it in your project" snippet runs as it is, and stays short."""
import re
import subprocess
import sys

from conftest import ROOT, ROOT_ENV


def test_the_use_it_in_your_project_snippet_runs_as_printed():
    text = open(f"{ROOT}/README.md", encoding="utf-8").read()
    section = text[text.index("## Use it in your project"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 20
    r = subprocess.run([sys.executable, "-c", code], cwd="/", env=ROOT_ENV, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.fullmatch(r"loss \d+\.\d\d, action \[2, 7\], chunk \[2, 16, 7\]\n", r.stdout), r.stdout


def test_the_readme_is_a_front_door_gif_commands_and_results_first_and_no_commit_hash():
    lines = open(f"{ROOT}/README.md", encoding="utf-8").read().splitlines()
    assert len(lines) <= 200
    head = "\n".join(lines[:70])
    assert "docs/rollouts.gif" in head and "python train.py" in head and "python -m pytest -q tests" in head
    assert "| world | command | seeds 0-199 | seeds 10000-10199 |" in head          # the headline table
    commit = r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b"       # hex with a digit and a letter
    hashes = [line for line in lines if re.search(commit, line)]
    assert not hashes, hashes                          # commits live in docs/results.md


def _shown(x):
    """A percentage as the README prints it: one decimal, 100 without one."""
    return "100" if round(x, 1) == 100 else f"{x:.1f}"


def test_every_pooled_rate_and_interval_in_the_readme_is_what_its_per_seed_counts_give():
    from sample import wilson_interval
    text = open(f"{ROOT}/README.md", encoding="utf-8").read()
    cell = r"\*\*([\d.]+)%\*\* \[([\d.]+), ([\d.]+)\] \(([\d.]+(?: / [\d.]+)+)\)"
    checked = 0
    for table in re.findall(r"(?:^\|.*\n)+", text, re.M):
        # per seed: 200 episodes a block in the headline table; 5 tasks x 50 in Meta-World's
        n = 250 if "5 tasks x 50" in table.splitlines()[0] else 200
        for pooled, lo, hi, seeds in re.findall(cell, table):
            rates = [float(r) for r in seeds.split(" / ")]
            counts = [round(r * n / 100) for r in rates]                   # each rate is whole episodes
            assert [_shown(100 * c / n) for c in counts] == [_shown(r) for r in rates], seeds
            total = len(counts) * n
            low, high = wilson_interval(sum(counts), total)
            assert (pooled, lo, hi) == (_shown(100 * sum(counts) / total), _shown(100 * low),
                                        _shown(100 * high)), (pooled, lo, hi, seeds)
            checked += 1
    assert checked >= 8, checked


def test_the_test_command_selects_the_derandomized_hypothesis_profile_that_ci_runs():
    """The README's test command, the one .ci/run runs, picks the 'ci' profile: the same examples every run,
    a deadline per example that a loaded 2-core machine meets. Kills: a profile without derandomize, a
    deadline of Hypothesis' default 200 ms, a test command or CI line without --hypothesis-profile=ci."""
    from datetime import timedelta

    from hypothesis import settings
    readme = open(f"{ROOT}/README.md", encoding="utf-8").read()
    command = re.search(r"^pip install -r requirements.txt && (python -m pytest[^#\n]*?)\s*(#|$)", readme,
                        re.M)
    assert command and "--hypothesis-profile=ci" in command.group(1).split()
    assert command.group(1) in open(f"{ROOT}/.ci/run", encoding="utf-8").read()
    ci = settings.get_profile("ci")
    assert ci.derandomize and ci.deadline is not None and ci.deadline >= timedelta(seconds=5)


def test_the_files_table_names_every_top_level_file_and_folder():
    """The README's Files block is the layout at a glance: every tracked top-level entry in it. Kills: a new
    top-level file left out of it."""
    text = open(f"{ROOT}/README.md", encoding="utf-8").read()
    block = re.search(r"## Files\n```\n(.*?)```", text, re.S).group(1)
    named = set(re.findall(r"[\w.-]+\.(?:py|txt)|\w+/", block))
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    top = {p.split("/")[0] + ("/" if "/" in p else "") for p in tracked if not p.startswith(".")}
    top -= {"README.md"}
    assert top and top <= named, sorted(top - named)
