"""Learning: the loss of a tiny config falls within a few dozen steps; train.py then sample.py run end to
end."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import batch_loss, build, tiny_options
from data import reach2d as R
from sample import to_torch
from tbd_vla import mask_tokens, normalize, soft_bin_targets, to_bins

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def batch(n, seed):
    b = R.training_batch(np.random.default_rng(seed), n, 16)
    keep = ("observation.image", "observation.state", "task", "action", "ground.xy", "ground.present",
            "ground.goal")
    return to_torch({k: b[k] for k in keep}, "cpu")


@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_loss_falls_clearly_within_a_few_dozen_steps(sigma):
    """With soft targets the cross-entropy cannot fall below the targets' entropy, so what must fall is
    the excess over that floor (the KL divergence to the target); for one-hot targets the floor is 0."""
    torch.manual_seed(0)
    model = build(**tiny_options(words=R.VOCAB, ground_colours=R.COLOUR_NAMES, target_sigma=sigma))
    model.set_stats([-1, -1, -R.VMAX, -R.VMAX], [1, 1, R.VMAX, R.VMAX], [-R.VMAX] * 2, [R.VMAX] * 2)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    b = batch(16, 0)
    g = lambda: torch.Generator().manual_seed(0)            # the same masks each step: a fixed objective
    c = model.cfg
    u = normalize(b["action"], model.action_lo, model.action_hi).reshape(16, -1)
    _, masked = mask_tokens(to_bins(u, c.N_b), model.B, -1, c.mask_rule, c.p_full, c.p_full_first, g())
    p = soft_bin_targets(u, c.N_b, sigma)
    floor = (-(p * p.clamp_min(1e-12).log()).sum(-1) * masked).sum() / masked.sum()
    first = batch_loss(model, b, generator=g())["action_loss"].item() - floor
    for _ in range(40):
        loss = batch_loss(model, b, generator=g())["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = batch_loss(model, b, generator=g())["action_loss"].item() - floor
    assert last < 0.6 * first, (first, last)


def test_train_then_sample_end_to_end(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "train.py", f"--out_dir={out}", "--max_iters=6", "--batch_size=4",
                        "--log_interval=3", "--eval_episodes=4", "--stats_samples=64", "--d_model=32",
                        "--n_layer=1"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "step     6/6" in r.stdout and "success" in r.stdout and "ETA" in r.stdout
    assert (out / "ckpt.pt").exists() and not (out / "ckpt.pt.tmp").exists()
    js, gif = tmp_path / "eval.json", tmp_path / "roll.gif"
    r = subprocess.run([sys.executable, "sample.py", f"--ckpt={out / 'ckpt.pt'}", "--episodes=3",
                        f"--json={js}",
                        f"--gif={gif}", "--gif_episodes=1", "--latency=2", "--rtc=rtc"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    assert set(res) >= {"success_rate", "episodes", "ci95", "latency_ms_median", "forward_passes_per_chunk"}
    assert res["episodes"] == 3 and 0 <= res["ci95"][0] <= res["success_rate"] <= res["ci95"][1] <= 1
    assert gif.stat().st_size > 0


def test_unknown_or_mistyped_config_keys_are_refused_with_the_valid_keys():
    env = {**os.environ, "PYTHONPATH": ROOT}
    for arg, msg, lists_keys in (("--max_iter=5", "unknown config key 'max_iter'", True),
                                 ("--lr 3", "use --key=value", True),
                                 ("--batch_size=big", "--batch_size expects int", False),
                                 ("--n_layer=2.5", "--n_layer expects int", False)):
        r = subprocess.run([sys.executable, "train.py", arg], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode != 0 and msg in r.stderr, (arg, r.stderr)
        assert ("max_iters" in r.stderr) == lists_keys, r.stderr   # an unknown key lists the valid ones
