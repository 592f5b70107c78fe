"""Data-parallel training: torchrun with 2 CPU (gloo) processes keeps the ranks' weights identical."""
import os
import subprocess
import sys

import numpy as np
import torch

from conftest import ROOT_ENV
from data import reach2d as R
from tbd_grounding import build_model
from train import rank_rng

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--d_model=32", "--n_layer=1", "--batch_size=8", "--stats_samples=64", "--eval_episodes=0",
        "--log_interval=1"]


def test_each_rank_draws_different_training_scenes():
    seeds = [rank_rng(0, r, 2).integers(R.TRAIN_SEED_MIN, 2**31 - 1, size=8) for r in range(2)]
    assert not set(seeds[0]) & set(seeds[1])
    # reproducible
    assert np.array_equal(seeds[0], rank_rng(0, 0, 2).integers(R.TRAIN_SEED_MIN, 2**31 - 1, size=8))


def test_two_gloo_processes_end_with_identical_weights_that_have_moved(tmp_path):
    out = tmp_path / "ddp"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        os.path.join(ROOT, "tests", "ddp_probe.py"), f"--out_dir={out}",
                        "--max_iters=4", *TINY],
                       cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("step     4/4") == 1, r.stdout          # only rank 0 logs
    assert "2 processes" in r.stdout
    # train.py gave each rank rank_rng's stream:
    ckpt = torch.load(out / "ckpt.pt", weights_only=True)
    # a PCG64 stream's increment never changes
    incs = [s["state"]["inc"] for s in ckpt["numpy_rng"]]
    assert incs == [rank_rng(0, r,
                             2).bit_generator.state["state"]["inc"] for r in range(2)] and incs[0] != incs[1]
    w0, w1 = (torch.load(out / f"rank{i}.pt", weights_only=True) for i in range(2))
    torch.manual_seed(0)                                            # train.py's initialization, seed=0
    init, _ = build_model({**R.MODEL_OPTIONS, "d_model": 32, "n_layer": 1})
    params = {n: p for n, p in init.named_parameters()}
    assert all(torch.equal(w0[n], w1[n]) for n in params)                  # the ranks agree exactly
    matrices = [n for n, p in params.items() if p.dim() >= 2]
    assert all(not torch.equal(w0[n], params[n]) for n in matrices)        # and training moved them
