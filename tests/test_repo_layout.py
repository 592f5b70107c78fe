"""The repository's shape, as the design card states it: tbd_vla.py can be copied alone (policy.py with it),
data/ has no import circle, experiments/bench.py does not lean on the tests nor they on it, no line runs
past 110 characters,
and the README's line counts are the files'."""
import ast
import glob
import os
import re
import subprocess
import sys

from conftest import ROOT


def imports(path):
    """The top-level module names a file imports (absolute imports; `from data import x` gives data.x)."""
    names = set()
    for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_tbd_vla_imports_only_torch_and_the_standard_library():
    roots = {n.split(".")[0] for n in imports(f"{ROOT}/tbd_vla.py")}
    assert roots - {"torch"} <= set(sys.stdlib_module_names), roots


def test_policy_imports_only_torch_the_standard_library_and_the_method_files():
    """policy.py runs tbd_vla.py's model with tbd_variants.py's decoding options; tbd_checkpoint.py only
    inside save_pretrained and from_pretrained."""
    roots = {n.split(".")[0] for n in imports(f"{ROOT}/policy.py")}
    ours = {"torch", "tbd_vla", "tbd_variants", "tbd_checkpoint"}
    assert "tbd_vla" in roots and roots - ours <= set(sys.stdlib_module_names), roots


def test_every_class_name_is_defined_once_in_the_project():
    """One class per name: no TBDVLA or TBDConfig of a second file extending the first under its name.
    Kills: a class of tbd_grounding.py or tbd_variants.py named like one of tbd_vla.py."""
    paths = [p for p in glob.glob(f"{ROOT}/**/*.py", recursive=True)
             if "/tests/" not in p and not os.path.islink(p)]
    seen = {}
    for path in paths:
        for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
            if isinstance(node, ast.ClassDef):
                seen.setdefault(node.name, []).append(os.path.relpath(path, ROOT))
    assert {"TBDVLA", "TBDConfig", "Grounding", "GroundingConfig", "TBDPolicy"} <= set(seen)
    twice = {name: where for name, where in seen.items() if len(where) > 1}
    assert not twice, twice


def test_the_two_files_have_no_line_over_100_characters_and_no_function_over_45_lines():
    for name in ("tbd_vla.py", "policy.py"):
        text = open(f"{ROOT}/{name}", encoding="utf-8").read()
        long = [i + 1 for i, line in enumerate(text.splitlines()) if len(line) > 100]
        assert not long, f"{name}: lines over 100 characters: {long}"
        funcs = [n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.FunctionDef)]
        assert funcs
        big = {n.name: n.end_lineno - n.lineno + 1 for n in funcs if n.end_lineno - n.lineno + 1 > 45}
        assert not big, f"{name}: functions over 45 lines: {big}"


def test_tbd_vla_is_a_few_hundred_short_lines_of_short_functions():
    """The paper's method in one readable file: at most 730 lines and 38,000 bytes (the aim was 550 and
    30,000: docs/results.md says by how much it is missed), its non-blank lines 60 characters long on
    average (nanoGPT's model.py: 55), no function over 45 lines or 13 parameters (self aside, *args and
    **kwargs counted)."""
    text = open(f"{ROOT}/tbd_vla.py", encoding="utf-8").read()
    lines = text.splitlines()
    filled = [line for line in lines if line.strip()]
    assert len(lines) <= 730 and len(text.encode()) <= 38_000, (len(lines), len(text.encode()))
    assert sum(map(len, filled)) / len(filled) <= 60, sum(map(len, filled)) / len(filled)
    funcs = [n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.FunctionDef)]
    params = {n.name: len(n.args.args) + len(n.args.kwonlyargs) + (n.args.vararg is not None)
              + (n.args.kwarg is not None) - (n.args.args[:1] != [] and n.args.args[0].arg == "self")
              for n in funcs}
    assert len(params) > 30 and not {k: v for k, v in params.items() if v > 13}, params


def test_tbd_vla_names_none_of_the_other_pieces_and_carries_no_hook_for_them():
    """The grounding part (tbd_grounding.py) and the four research variants (mode-local decoding,
    temperature sampling, soft in-painting, training-time RTC's given prefix: tbd_variants.py) plug in
    through TBDVLA's arguments; tbd_vla.py names none of their code nor the hooks they once overrode, and
    they import it, never the other way round. Kills: a ground_prompt / ground_loss / ground_decode hook, a
    decode_keys list, an `if decoding == 'mode'` branch."""
    text = open(f"{ROOT}/tbd_vla.py", encoding="utf-8").read()
    words = set(re.findall(r"\w+", text))
    theirs = {"mode_window", "temperature", "in_paint_prefix", "in_painting_prior", "soft_in_painting",
              "given", "prefix_steps", "mode_expectation", "sampled_commit", "goal_query", "answer_bins",
              "ground_colours", "ground_prompt", "ground_loss", "ground_decode", "decode_keys",
              "prompt_spans", "tbd_grounding", "tbd_variants", "grounding"}
    assert not theirs & words, theirs & words
    assert not re.search(r"""\bsoft\s*=|["'](soft|mode)["']""", text)   # the options soft=, decoding='mode'
    assert len(words) > 500 and re.search(r"""["']argmax["']""", text)    # the checks see the file
    for other in ("tbd_grounding.py", "tbd_variants.py"):
        assert {"tbd_vla"} <= {n.split(".")[0] for n in imports(f"{ROOT}/{other}")}
    assert not {n.split(".")[0] for n in imports(f"{ROOT}/tbd_vla.py")} & {"tbd_grounding", "tbd_variants"}


def test_policy_fits_in_370_lines():
    """The aim is 300 (docs/results.md says by how much it is missed): LeRobot's own keywords (RTC's
    inference_delay), padded images and the guard that no normalized_by is silently wrong took it past."""
    assert len(open(f"{ROOT}/policy.py", encoding="utf-8").read().splitlines()) <= 370


def test_the_data_modules_import_each_other_without_a_circle():
    mods = {os.path.basename(p)[:-3]: p for p in glob.glob(f"{ROOT}/data/*.py")
            if not p.endswith("__init__.py")}
    graph = {m: {n.split(".", 1)[1] for n in imports(p) if n.startswith("data.")} & set(mods) for m,
             p in mods.items()}
    assert graph["reach2d"] and graph["detour"], graph           # the check sees the imports it should

    def visit(m, path):
        assert m not in path, f"import circle: {' -> '.join(path + [m])}"
        for n in graph[m]:
            visit(n, path + [m])
    for m in graph:
        visit(m, [])


def test_bench_imports_nothing_from_the_tests_and_the_tests_of_the_method_nothing_from_bench():
    for name in ("bench.py", "bench_rtc.py", "bench_speed.py"):
        text = open(f"{ROOT}/experiments/{name}", encoding="utf-8").read()
        assert not re.search(r"\btests\b.*sys\.path|import (test_|conftest)|from (test_|conftest)", text)
        names = imports(f"{ROOT}/experiments/{name}")
        assert not any(n.startswith(("test_", "conftest", "tests")) for n in names)
    for path in glob.glob(f"{ROOT}/tests/test_*.py"):
        if not path.endswith("test_bench.py"):                  # the benchmark's own tests
            assert not {n.split(".")[0] for n in imports(path)} & {"bench", "bench_rtc", "bench_speed"}, path


def test_no_python_line_is_over_110_characters_and_bench_stays_under_700_lines():
    paths = glob.glob(f"{ROOT}/*.py") + glob.glob(f"{ROOT}/data/*.py") + glob.glob(f"{ROOT}/tests/*.py") \
        + glob.glob(f"{ROOT}/experiments/*.py") \
        + glob.glob(f"{ROOT}/docs/*.py") + glob.glob(f"{ROOT}/lerobot_plugin/**/*.py", recursive=True)
    long = {os.path.relpath(p, ROOT): [i + 1 for i,
                                       line in enumerate(open(p, encoding="utf-8")) if len(line) > 111]
            for p in paths}
    assert not {p: v for p, v in long.items() if v}, long
    assert len(open(f"{ROOT}/experiments/bench.py", encoding="utf-8").read().splitlines()) <= 700


def test_the_readme_line_counts_are_the_files():
    text = open(f"{ROOT}/README.md", encoding="utf-8").read()
    block = re.search(r"`(wc -l [^`]+)` gives\n\n```\n(.*?)```", text, re.S)
    assert block, "the README gives its line counts as the output of a wc -l command"
    cmd, pasted = block.groups()
    out = subprocess.run(cmd, shell=True, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    squash = lambda s: [line.split() for line in s.strip().splitlines()]
    assert squash(pasted) == squash(out), f"re-paste the output of `{cmd}`:\n{out}"


def test_tbd_vla_copied_alone_trains_and_decodes_the_papers_model(tmp_path):
    """The copy-paste promise: tbd_vla.py in an empty folder builds the default model (the paper's, no
    grounding part), fits a fixed batch on random tensors (its loss falls) and decodes a chunk with the KV
    cache, the same as without it, with no other file of the project there. Kills: an import of another
    project file, a cache that diverges from recomputing."""
    import shutil
    shutil.copy(f"{ROOT}/tbd_vla.py", tmp_path / "tbd_vla.py")
    script = """
import torch
from tbd_vla import TBDConfig, TBDVLA
torch.manual_seed(0)
cfg = TBDConfig(d_model=32, n_layer=2, n_head=2, N_b=16, target_sigma=0.0, words=("reach", "red"))
model = TBDVLA(cfg)                     # one-hot targets (the paper's): the loss can fall towards 0
images = [torch.rand(4, 3, 32, 32)]
state = torch.rand(4, 4) * 2 - 1
tasks = ["reach red", "reach blue", "reach red", "reach blue"]
action = torch.linspace(-0.8, 0.8, 16)[None, :, None].expand(4, 16, 2).contiguous()
opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
losses = []
for step in range(40):
    out = model.loss(images, state, tasks, action, generator=torch.Generator().manual_seed(step))
    opt.zero_grad()
    out["loss"].backward()
    opt.step()
    losses.append(out["loss"].item())
chunk = model.eval().decode_chunk(images, state, tasks)
again = model.decode_chunk(images, state, tasks, use_cache=False)
same = torch.equal(chunk["tokens"], again["tokens"]) and torch.allclose(chunk["actions"], again["actions"],
                                                                        atol=1e-5)
print(sum(losses[:5]) / 5, sum(losses[-5:]) / 5, list(chunk["actions"].shape), "ground_loss" in out, same)
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env={**env, "OMP_NUM_THREADS": "1"},
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    first = float(run.stdout.split()[0])
    last = float(run.stdout.split()[1])
    assert last < 0.7 * first, run.stdout
    assert "[4, 8, 2] False True" in run.stdout, run.stdout   # H_a = 8 actions of D_a = 2, no grounding loss


def test_data_imports_nothing_from_the_scripts():
    """data/ is the worlds and the episode format: it may use the method's files, never train.py, sample.py,
    the experiments or the tests (it once imported sample.py, which imported it back). Kills:
    data/metaworld.py evaluating with sample.py's helpers again."""
    scripts = {"train", "sample", "experiments", "bench", "bench_rtc", "bench_speed", "conftest", "tests"}
    found = {os.path.relpath(p, ROOT): {n.split(".")[0] for n in imports(p)} & scripts
             for p in glob.glob(f"{ROOT}/data/*.py")}
    assert found and not {p: v for p, v in found.items() if v}, found
