"""Checkpoints: plain types, atomic writes, weights_only loading, and clear errors for bad files."""

import os

import pytest
import torch

from conftest import ROOT, build, decode, grounding_of, load, tiny_options
from tbd_checkpoint import FORMAT_VERSION, load_checkpoint, save_checkpoint
from tbd_vla import TBDConfig


def test_round_trip_gives_the_same_policy(tmp_path, obs):
    torch.manual_seed(0)
    model = build(**tiny_options()).eval()                 # tied head, as train.py builds it
    model.set_stats([-1, -2, -3, -4], [1, 2, 3, 4], [-0.5, -0.5], [0.5, 0.5])
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model), iter_num=7)
    loaded, ckpt = load(path)
    assert ckpt["iter_num"] == 7 and ckpt["format_version"] == FORMAT_VERSION
    assert loaded.cfg == model.cfg
    a, b = decode(model, obs), decode(loaded.eval(), obs)
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])


def test_loading_uses_weights_only(tmp_path, monkeypatch, model):
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model))
    seen = {}
    real = torch.load

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    load_checkpoint(path)
    assert seen.get("weights_only") is True


class Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_a_checkpoint_carrying_a_pickled_object_is_refused(tmp_path, model):
    path = str(tmp_path / "evil.pt")
    torch.save({"format_version": FORMAT_VERSION, "class": "TBDVLA", "config": model.cfg.to_dict(),
                "model": model.state_dict(),
                "payload": Evil()}, path)
    with pytest.raises(ValueError, match="plain"):
        load_checkpoint(path)


def test_a_corrupt_or_truncated_checkpoint_gives_a_clear_error(tmp_path, model):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(str(path), model, grounding_of(model))
    path.write_bytes(path.read_bytes()[: 1000])
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(str(path))


def test_a_checkpoint_from_another_config_or_format_is_refused(tmp_path, model):
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model))
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["d_model"] = 64
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="does not match"):
        load_checkpoint(path)
    ckpt["format_version"] = 0
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="format_version"):
        load_checkpoint(path)
    ckpt["format_version"], ckpt["config"]["colour"] = FORMAT_VERSION, 1
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="unknown TBDConfig keys"):
        load_checkpoint(path)


def test_an_interrupted_write_leaves_the_previous_checkpoint_loadable(tmp_path, monkeypatch, model):
    """The crash comes after some bytes went out, so a save that wrote straight to `path` would leave a
    truncated file there."""
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model), iter_num=1)
    real_save = torch.save

    def crash(obj, f, *a, **kw):
        real_save(obj, f, *a, **kw)
        if hasattr(f, "truncate"):
            f.truncate(100)                             # half-written
        else:
            open(f, "r+b").truncate(100)
        raise KeyboardInterrupt("killed mid-save")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, model, grounding_of(model), iter_num=2)
    monkeypatch.undo()
    assert load_checkpoint(path)[2]["iter_num"] == 1


def test_the_checkpoint_holds_plain_types_only(tmp_path, model):
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model))
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["class"] == "TBDVLA" and ckpt["grounding"]["class"] == "Grounding"
    for part in (ckpt["config"], ckpt["grounding"]["config"]):
        assert isinstance(part, dict)
        assert all(isinstance(v, (int, float, str, list, bool)) for v in part.values())
    assert TBDConfig.from_dict(ckpt["config"]) == model.cfg


def test_a_checkpoint_of_the_previous_format_still_loads_and_decodes_the_same(tmp_path, obs):
    """Format 2 had two decoder options (at 0 in every checkpoint train.py wrote) and no stats_set; it loads
    as a
    model whose statistics count as set. One of those options at a value this decoder lacks is refused."""
    torch.manual_seed(0)
    model = build(**tiny_options()).eval()                 # tied head, as train.py builds it
    model.set_stats([-1, -2, -3, -4], [1, 2, 3, 4], [-0.5, -0.5], [0.5, 0.5])
    path = str(tmp_path / "ckpt.pt")
    save_checkpoint(path, model, grounding_of(model))
    ckpt = torch.load(path, weights_only=True)
    del ckpt["model"]["stats_set"]
    ckpt["format_version"] = 2                  # one flat config of every class's fields
    ckpt["model_args"] = {**ckpt.pop("config"), **ckpt.pop("grounding")["config"], "commit_noise": 0.0,
                          "first_commit": 0}
    del ckpt["class"]
    torch.save(ckpt, path)
    loaded, _ = load(path)
    assert bool(loaded.stats_set) and loaded.cfg == model.cfg
    assert torch.equal(decode(loaded.eval(), obs)["tokens"], decode(model, obs)["tokens"])
    ckpt["model_args"]["commit_noise"] = 1.0
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="commit_noise"):
        load_checkpoint(path)


def test_a_format_3_checkpoint_of_the_single_model_file_loads_and_decodes_as_it_did():
    """tests/fixtures/format3_tiny.pt was written at commit 0a457a2, before the grounding part and the
    variants left tbd_vla.py (its model_args carry mode_window and temperature); format3_tiny_expected.pt
    holds what that code decoded from it: every pass's logits, the grounding answer, the tokens, the
    actions."""
    path = os.path.join(ROOT, "tests", "fixtures", "format3_tiny.pt")
    model, ckpt = load(path)
    want = torch.load(os.path.join(ROOT, "tests", "fixtures", "format3_tiny_expected.pt"), weights_only=True)
    assert ckpt["format_version"] == 3 and ckpt["class"] == "TBDVLA"
    assert ckpt["grounding"]["class"] == "Grounding"
    flat = torch.load(path, weights_only=True)["model_args"]         # one config of every class's fields
    assert {"mode_window", "temperature", "goal_query"} <= set(flat)
    out = decode(model.eval(), want["obs"], horizon=16)
    logits = torch.stack([t["logits"] for t in out["trace"]])        # [passes, N, B, N_b]
    torch.testing.assert_close(logits, want["logits"], atol=1e-5, rtol=0)
    assert torch.equal(out["tokens"], want["tokens"])
    torch.testing.assert_close(out["goal"], want["goal"], atol=0, rtol=0)
    torch.testing.assert_close(out["actions"], want["actions"], atol=1e-6, rtol=0)
