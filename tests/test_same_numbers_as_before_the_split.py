"""The split into tbd_vla.py (the method) and policy.py (the runtime) changed no number: the losses of the
toy's
default model over its first training steps and the tokens a small model decodes are those recorded with the
single-file tbd_vla.py of commit 04e0b64 (tests/fixtures/before_split.json)."""
import json
import os

import numpy as np
import torch

from conftest import ROOT, decode, make_model, make_obs
from data import reach2d
from policy import model_loss
from tbd_grounding import build_model
from sample import to_torch

BEFORE = json.load(open(os.path.join(ROOT, "tests", "fixtures", "before_split.json")))


def test_the_default_models_first_training_steps_give_the_recorded_losses():
    torch.manual_seed(0)
    model, grounding = build_model(reach2d.WORLD_OPTIONS["reach2d"])
    s = reach2d.training_batch(np.random.default_rng(1), 256, 16, 0.6, 0.02)
    act = s["action"].reshape(-1, 2)
    model.set_stats(s["observation.state"].min(0), s["observation.state"].max(0), act.min(0), act.max(0))
    batch = to_torch(reach2d.training_batch(np.random.default_rng(0), 8, 16, prefix_frac=0.5), "cpu")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for step in range(3):
        out = model_loss(model, batch, generator=torch.Generator().manual_seed(step), grounding=grounding)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append([out["loss"].item(), out["action_loss"].item(), out["ground_loss"].item()])
    np.testing.assert_allclose(losses, BEFORE["default_losses"], rtol=1e-5)


def test_a_small_model_decodes_the_recorded_tokens_and_actions():
    """Tokens exactly (the recorded decode's closest confidence tie is 6e-5 apart), actions and the first
    pass's
    logits to float tolerance."""
    model = make_model(seed=4)
    out = decode(model, make_obs(model.cfg, seed=5), horizon=16)
    assert out["tokens"].tolist() == BEFORE["tiny_tokens"]
    np.testing.assert_allclose(out["actions"].numpy(), BEFORE["tiny_actions"], atol=1e-5)
    np.testing.assert_allclose(out["trace"][0]["logits"].numpy(), BEFORE["tiny_first_logits"], atol=1e-4)
