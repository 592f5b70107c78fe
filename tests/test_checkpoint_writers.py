"""Every checkpoint the project writes loads through every reader with default arguments, or is refused
with a message that names what is missing: train.py's ckpt.pt and TBDPolicy.save_pretrained's folder, read
by policy.py (TBDPolicy.from_pretrained), sample.py (its --ckpt, load_checkpoint) and the checkpoint module;
each records its class and its full config. The plugin's LeRobot folders are in test_lerobot_plugin.py."""
import json
import os
import subprocess
import sys

import pytest
import torch

from conftest import ROOT, ROOT_ENV, build, grounding_of, make_model, make_obs, tiny_options
from policy import TBDPolicy
from tbd_checkpoint import load_checkpoint, load_pretrained, save_checkpoint


def trained_by_train_py(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "train.py", "--max_iters=2", "--batch_size=4", "--d_model=32",
                        "--n_layer=1", "--eval_episodes=0", "--probe_scenes=0", "--stats_samples=32",
                        f"--out_dir={out}"], cwd=ROOT, env=ROOT_ENV, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return out / "ckpt.pt"


def test_train_pys_checkpoint_records_its_class_and_full_config_and_loads_through_every_reader(tmp_path):
    """Kills: a checkpoint without the grounding part's config (the reload would build the paper's
    prompt, whose vocabulary does not match), a reader that needs an argument to find the class."""
    path = trained_by_train_py(tmp_path)
    raw = torch.load(path, weights_only=True)
    assert raw["class"] == "TBDVLA" and raw["grounding"]["class"] == "Grounding"
    assert raw["config"]["d_model"] == 32 and raw["grounding"]["config"]["goal_query"] is True
    model, grounding, _ = load_checkpoint(str(path))
    policy = TBDPolicy.from_pretrained(str(path))                 # a file: train.py's, default options
    assert grounding is not None and policy.grounding.cfg == grounding.cfg
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                  policy.model.state_dict().values()))
    assert model.state_dict().keys() == policy.model.state_dict().keys()
    r = subprocess.run([sys.executable, "sample.py", f"--ckpt={path}", "--episodes=2"], cwd=ROOT,
                       env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "success" in r.stdout, r.stderr[-2000:]


def test_a_save_pretrained_folder_loads_through_every_reader_with_its_options(tmp_path):
    """Kills: a folder that sample.py cannot read, or a reload that drops the policy's options."""
    torch.manual_seed(0)
    model = build(**tiny_options()).eval()                   # tied head, as train.py builds it
    model.set_stats([-1.5] * 4, [2.0] * 4, [-0.3, -0.4], [0.2, 0.3])
    policy = TBDPolicy(model, grounding_of(model), H_a=4, latency=2, n_d=3)
    policy.save_pretrained(str(tmp_path / "p"))
    config = json.load(open(tmp_path / "p" / "config.json"))
    assert config["class"] == "TBDVLA" and config["grounding"]["class"] == "Grounding"
    again = TBDPolicy.from_pretrained(str(tmp_path / "p"))
    assert again.options == policy.options and again.grounding.cfg == policy.grounding.cfg
    loaded, grounding, ckpt = load_checkpoint(str(tmp_path / "p"))
    assert ckpt["policy"] == policy.options and grounding.cfg == policy.grounding.cfg
    obs = make_obs(model.cfg)
    a, b = policy.predict_action_chunk(obs), again.predict_action_chunk(obs)
    assert torch.equal(a, b)
    r = subprocess.run([sys.executable, "sample.py", f"--ckpt={tmp_path / 'p'}", "--episodes=2"], cwd=ROOT,
                       env=ROOT_ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "success" in r.stdout, r.stderr[-2000:]


def test_a_model_saved_without_its_grounding_part_is_refused_on_load_not_run_wrong(tmp_path):
    """A model built with the grounding part's prompt but saved as the paper's: its vocabulary and the
    paper's differ, so the reload refuses by name instead of decoding with another prompt."""
    model = make_model()
    save_checkpoint(str(tmp_path / "ckpt.pt"), model)                # no grounding given
    with pytest.raises(ValueError, match="does not match its model config"):
        load_checkpoint(str(tmp_path / "ckpt.pt"))


def test_a_lerobot_folder_or_nothing_is_refused_by_name(tmp_path):
    """The plugin's folders (config.json, model.safetensors) are LeRobot's to read; an empty folder has
    nothing to read."""
    (tmp_path / "lr").mkdir()
    (tmp_path / "lr" / "model.safetensors").write_bytes(b"")
    for reader in (load_checkpoint, load_pretrained, TBDPolicy.from_pretrained):
        with pytest.raises(ValueError, match="TBDVLAPolicy.from_pretrained"):
            reader(str(tmp_path / "lr"))
        with pytest.raises(FileNotFoundError, match="no train.py checkpoint"):
            reader(str(tmp_path / "nothing"))
    assert not os.path.exists(tmp_path / "nothing")


def test_an_old_checkpoint_is_read_with_a_warning_and_converted_once_to_the_same_decoder(tmp_path):
    """A format-3 checkpoint (one flat config) warns, naming the command that converts it; the converted
    file is format 4, loads without a warning and decodes bitwise as the old one. Kills: a conversion that
    drops the grounding part or the training state."""
    import warnings
    from conftest import decode, load
    old = os.path.join(ROOT, "tests", "fixtures", "format3_tiny.pt")
    with pytest.warns(UserWarning, match="python tbd_checkpoint.py"):
        model, ckpt = load(old)
    r = subprocess.run([sys.executable, "tbd_checkpoint.py", old, str(tmp_path / "new.pt")], cwd=ROOT,
                       env=ROOT_ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "format 4" in r.stdout, r.stderr[-2000:]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again, new = load(str(tmp_path / "new.pt"))
    assert new["format_version"] == 4 and new["grounding"] == ckpt["grounding"]
    assert {k for k in ckpt if k not in ("model_args",)} <= set(new)
    obs = make_obs(model.cfg)
    a, b = decode(model.eval(), obs, horizon=16), decode(again.eval(), obs, horizon=16)
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])
