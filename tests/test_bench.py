"""experiments/bench.py runs end to end on a tiny budget, and its pass column is counted, equal to
ceil(H_a/m) * n_d."""
import re
import subprocess
import sys

from conftest import ROOT, ROOT_ENV
from data.perturb import TYPES

sys.path.insert(0, f"{ROOT}/experiments")       # `import bench`, as the experiments import each other
BENCH = "experiments/bench.py"


def test_bench_quick_runs_every_part_and_counts_passes(tmp_path):
    r = subprocess.run([sys.executable, BENCH, "--quick", f"--runs={tmp_path / 'runs'}", "--episodes=3",
                        "--train_args=--max_iters=2 --stats_samples=32 --batch_size=4",
                        f"--plot={tmp_path / 'lat.json'}",
                        "--seeds=0", "--demo_counts=4"],                        # every part
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout
    for title in ("Design choices", "Latency and real-time chunking", "Inference speed breakdown",
                  "Cost growth", "Training: success against steps", "Robustness", "Recorded demonstrations",
                  "One default training step, side by side", "Where RTC loses to naive switching",
                  "Continuity at chunk boundaries"):
        assert title in out, title
    same = re.search(r"(\d+) of (\d+) chunks the same tokens", out)
    assert same and same[1] == same[2], "the KV cache must give every chunk recomputing gives"
    design = [l for l in out.split("### Design choices")[1].split("###")[0].splitlines()
              if l.startswith("| m=")]
    # m in {1, 4, 16} x n_d in {1, 2, B} x two rules, 2 mode-local
    assert len(design) == 18
    for row in design:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[-3]) == float(cells[-2]), row          # counted passes == ceil(H_a/m) * n_d
    r = subprocess.run([sys.executable, "docs/figures.py", f"--latency_table={tmp_path / 'lat.json'}",
                        f"--out={tmp_path / 'lat.png'}"], cwd=ROOT, env=ROOT_ENV, capture_output=True,
                       text=True)
    assert r.returncode == 0 and (tmp_path / "lat.png").stat().st_size > 0, r.stderr
    section = out.split("### Latency")[1].split("###")[0]
    rows = lambda text: [l.split("|")[1].strip() for l in text.splitlines() if l.startswith("| ")
                         and "lat=" not in l]
    success, continuity = section.split("Continuity at chunk boundaries")
    from bench import LATENCY_ROWS                    # none, naive, RTC x freeze, soft, training-time RTC
    assert rows(success) == [r[0] for r in LATENCY_ROWS]
    assert rows(continuity) == rows(success)          # the same rules, the boundary changes of each
    robust = [l for l in out.split("### Robustness")[1].split("###")[0].splitlines() if l.startswith("| ")
              and "level" not in l]
    # every perturbation type, phrasing too
    assert [l.split("|")[1].strip() for l in robust] == list(TYPES)
    assert "\n| 4 | " in out.split("### Recorded demonstrations")[1]       # the row of the 4-episode file
    from bench import PAPER_ROWS
    paper = out.split("### The paper's recipe against this project's")[1].split("###")[0]
    rows = [l for l in paper.splitlines() if l.startswith("| ") and "[" in l]
    assert [l.split("|")[1].strip() for l in rows] == [n for n, _, _ in PAPER_ROWS]
    # a time
    assert all(len(l.strip("|").split("|")) == 7 and l.split("|")[-2].strip().isdigit() for l in rows)
    rtc = out.split("### Where RTC loses to naive switching")[1].split("###")[0]
    assert "| 4 | naive | " in rtc and "| 4 | rtc | " in rtc            # --quick's latencies are 0 and 4


def test_bench_quick_runs_the_detour_parts(tmp_path):
    """The decoders side by side, the going-round probes and the latency table run end to end on the detour
    world; the latency table executes --latency_H_a steps, so it reaches L=6 past the checkpoint's H_a=2,
    on the held-out block --seed_offset names."""
    r = subprocess.run([sys.executable, BENCH, "--quick", f"--runs={tmp_path / 'runs'}", "--episodes=3",
                        "--train_args=--max_iters=2 --stats_samples=32 --batch_size=4", "--seeds=0",
                        "--world=detour",
                        "--part=decoders,detour,latency,paper_recipe", "--latencies=0,6", "--plot=",
                        "--seed_offset=10000"],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    from bench import DECODER_ROWS
    decoders = r.stdout.split("### Decoders side by side")[1].split("###")[0]
    assert sum(l.startswith("| ") and "[" in l for l in decoders.splitlines()) == len(DECODER_ROWS)
    going = r.stdout.split("### The detour world: going round")[1]
    assert all(f"| 0 | {off:.2f} |" in going for off in (0.0, 0.08, 0.15))
    latency = r.stdout.split("### Latency and real-time chunking")[1]
    assert "H_a = 8" in latency.splitlines()[0] and "| lat=0 | lat=6 |" in latency
    assert "3 episodes each on seeds 10000-10002" in latency.splitlines()[0]
    assert "on the label's side" in going and going.count("\n| 0 | ") == 4          # 3 starts + the fit row
    paper = r.stdout.split("### The paper's recipe against this project's (detour")[1].split("###")[0]
    assert "| seeds 0-199 | seeds 10000-10199 | obstacle hits (each block) | training s" in paper
    rows = [l for l in paper.splitlines() if l.startswith("| ") and "[" in l]
    assert rows and all(len(l.strip("|").split("|")) == 6 and " / " in l.split("|")[-3] for l in rows)


def test_the_step_speed_part_times_an_older_model_file_beside_this_one():
    r = subprocess.run([sys.executable, BENCH, "--quick", "--part=step_speed",
                        f"--before={ROOT}/tbd_vla.py"],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    table = r.stdout.split("side by side")[1]
    rows = [l for l in table.splitlines() if l.startswith("| ") and "x |" in l]
    assert rows[0].startswith("| before (") and rows[0].endswith("| 1.00x |") and "bf16 autocast" in table
    assert all(float(l.split("|")[2]) > 0 for l in rows)


def test_design_table_block_sizes_make_valid_configs_on_both_worlds():
    """The design table trains m = 1, 4, 16 on either world; the detour world's n_d = 8 exceeds m = 1's B = 2
    tokens, so its m = 1 run trains with n_d = B (a config that train.py would otherwise refuse)."""
    import bench
    from data import reach2d
    from tbd_grounding import split_options
    for world in reach2d.WORLDS:
        for m in (1, 4, 16):
            over = bench.design_overrides(world, m)
            cfg = split_options({**reach2d.WORLD_OPTIONS[world], **over})[0]
            assert cfg.m == m and 1 <= cfg.n_d <= cfg.m * cfg.D_a
    assert bench.design_overrides("detour", 1) == {"m": 1, "n_d": 2}
    assert bench.design_overrides("reach2d", 1) == {"m": 1}


def test_bench_reads_the_command_line_of_every_script():
    r = subprocess.run([sys.executable, BENCH, "--part=design", "--bogus=1"], cwd=ROOT, env=ROOT_ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "unknown config key 'bogus'" in r.stderr and "Valid keys: " in r.stderr
    r = subprocess.run([sys.executable, BENCH, "--help"], cwd=ROOT, env=ROOT_ENV, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "# ---- config" in r.stdout and "torch_compile=False" in r.stdout
