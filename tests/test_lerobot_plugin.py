"""The LeRobot plugin against the real lerobot 0.4.4 (run in the venv of lerobot_plugin/venv.sh; skipped
without lerobot): LeRobot finds `tbd_vla`, lerobot-train trains it on a LeRobotDataset of toy episodes, the
checkpoint loads and acts, normalization has one owner and no wrong declaration is silent, and the toy's
episodes convert both ways without a wrong pixel."""
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

lerobot = pytest.importorskip("lerobot", reason="lerobot is not installed: bash lerobot_plugin/venv.sh makes "
                                                "the venv these tests run in")
from lerobot.configs.types import NormalizationMode  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors  # noqa: E402
from lerobot.processor import NormalizerProcessorStep  # noqa: E402
from lerobot.processor.converters import batch_to_transition, transition_to_batch  # noqa: E402

from data import episodes as E  # noqa: E402
from data.episodes import build_reach2d, load_episodes, to_lerobot  # noqa: E402
from lerobot_policy_tbd_vla import TBDVLAConfig, TBDVLAPolicy  # noqa: E402
from policy import TBDPolicy  # noqa: E402
from tbd_grounding import Grounding  # noqa: E402
from tbd_vla import TBDVLA  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEYS = ("observation.image", "observation.state", "action", "task", "episode_index", "frame_index")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """6 Reach2D episodes as a .npz and as a LeRobotDataset (with the grounding labels)."""
    d = tmp_path_factory.mktemp("toy")
    npz = build_reach2d(str(d / "toy.npz"), episodes=6)
    to_lerobot(npz, str(d / "ds"), repo_id="local/toy", log=lambda m: None)
    return npz, str(d / "ds"), d


def chunk_dataset(root, H_p=16):
    return LeRobotDataset("local/toy", root=root,
                          delta_timestamps={"action": [i / 10 for i in range(H_p)]})


def training_batch(root, n=32):
    loader = torch.utils.data.DataLoader(chunk_dataset(root), batch_size=n, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    return next(iter(loader))


# ---- discovery and the config
# --------------------------------------------------------------------------------
def test_lerobot_finds_the_policy_type_and_its_classes_by_name():
    assert get_policy_class("tbd_vla") is TBDVLAPolicy
    assert TBDVLAConfig(device="cpu").type == "tbd_vla"
    import lerobot_policy_tbd_vla.processor_tbd_vla as proc
    assert callable(proc.make_tbd_vla_pre_post_processors)


def test_the_install_adds_tbd_vla_and_the_plugin_and_no_generic_top_level_name():
    """From a folder outside the repository: tbd_vla and lerobot_policy_tbd_vla import, policy and data
    (this repository's generic names) do not."""
    code = ("import importlib.util as u; print([n for n in ('tbd_vla', 'lerobot_policy_tbd_vla', 'policy', "
            "'data', 'train', 'sample') if u.find_spec(n)])")
    r = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True, timeout=120,
                       env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert r.stdout.strip() == "['tbd_vla', 'lerobot_policy_tbd_vla']", r.stdout + r.stderr


@pytest.mark.parametrize("kind, mode", [("STATE", "MEAN_STD"), ("ACTION", "QUANTILES"),
                                        ("ACTION", "IDENTITY"), ("VISUAL", "MEAN_STD")])
def test_a_normalization_the_tokenizer_cannot_bin_exactly_is_refused_when_the_config_is_made(kind, mode):
    mapping = {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MIN_MAX,
               "ACTION": NormalizationMode.MIN_MAX, kind: NormalizationMode(mode)}
    with pytest.raises(ValueError, match=rf"normalizes {kind} by \['(MIN_MAX|IDENTITY)'\] only, not {mode}"):
        TBDVLAConfig(device="cpu", normalization_mapping=mapping)


def _features(**extra):
    from lerobot.configs.types import FeatureType, PolicyFeature
    kinds = {"observation.state": (FeatureType.STATE, (4,)), "action": (FeatureType.ACTION, (2,)),
             "observation.image": (FeatureType.VISUAL, (3, 32, 32))}
    kinds.update(extra)
    feats = {k: PolicyFeature(type=t, shape=s) for k, v in kinds.items() if v is not None for t, s in [v]}
    outputs = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    return {k: f for k, f in feats.items() if k not in outputs}, outputs


@pytest.mark.parametrize("change, message", [
    ({"observation.state": None}, "needs 'observation.state' and 'action' features"),
    ({"action": None}, "needs 'observation.state' and 'action' features"),
    ({"observation.image": None}, "reads RGB cameras"),
    ({"observation.image": ("VISUAL", (1, 32, 32))}, "reads RGB cameras"),
    ({"observation.images.top": ("VISUAL", (3, 32, 32))}, "reads RGB cameras"),
    ({"observation.velocity": ("STATE", (2,))}, "reads 'observation.state' alone, not"),
])
def test_every_feature_set_the_policy_cannot_read_is_refused_by_name(change, message):
    """Each refusal of validate_features, with its message; a set it reads (observation.ground.* labels
    beside) passes. Kills: dropping any one of its three checks (no state or action; a camera that is not
    RGB, or named neither observation.image nor observation.images.*; a second state feature)."""
    from lerobot.configs.types import FeatureType
    change = {k: None if v is None else (FeatureType[v[0]], v[1]) for k, v in change.items()}
    cfg = TBDVLAConfig(device="cpu")
    cfg.input_features, cfg.output_features = _features(**change)
    with pytest.raises(ValueError, match=message):
        cfg.validate_features()
    labels = {"observation.ground.goal": (FeatureType.STATE, (2,))}
    cfg.input_features, cfg.output_features = _features(**labels)
    cfg.validate_features()


def test_delta_indices_give_the_h_p_chunk_and_the_presets_are_train_pys_recipe():
    import train
    cfg = TBDVLAConfig(device="cpu", H_p=12, m=4)
    assert cfg.action_delta_indices == list(range(12)) and cfg.observation_delta_indices is None
    opt = cfg.get_optimizer_preset()
    assert (opt.lr, tuple(opt.betas), opt.weight_decay, opt.grad_clip_norm) == (
        train.learning_rate, (0.9, 0.95), train.weight_decay, train.grad_clip)
    w = torch.nn.Parameter(torch.zeros(1))
    adamw = torch.optim.AdamW([w], lr=opt.lr)
    sched = TBDVLAConfig(device="cpu").get_scheduler_preset().build(adamw, 3600)
    seen = []
    for _ in range(3600):
        seen.append(sched.get_last_lr()[0])
        adamw.step()
        sched.step()
    assert seen == pytest.approx([train.lr_at(i) for i in range(3600)], rel=1e-6)   # train.py's defaults


# ---- the dataset both ways
# -----------------------------------------------------------------------------------
def test_episodes_go_to_a_lerobot_dataset_and_back_bit_for_bit(toy, tmp_path):
    npz, root, _ = toy
    E.from_lerobot(LeRobotDataset("local/toy", root=root), str(tmp_path / "back.npz"), log=lambda m: None)
    a = load_episodes(npz)
    b = load_episodes(tmp_path / "back.npz")
    for k in KEYS:
        assert np.array_equal(a[k], b[k]), k
    ds = LeRobotDataset("local/toy", root=root)
    assert torch.equal(ds[7]["observation.ground.goal"], torch.from_numpy(a["ground.goal"][7]))
    assert ds.meta.features["observation.ground.xy"]["names"] == {"colours": list(a["ground.colours"])}


def test_uint8_frames_are_taken_as_uint8_not_scaled_again(toy, tmp_path):
    npz, root, _ = toy
    to_uint8 = lambda x: (x * 255).round().to(torch.uint8)              # what a user's transform may give
    as_uint8 = LeRobotDataset("local/toy", root=root, image_transforms=to_uint8)
    assert as_uint8[0]["observation.image"].dtype == torch.uint8
    E.from_lerobot(as_uint8, str(tmp_path / "u8.npz"), log=lambda m: None)
    assert np.array_equal(load_episodes(tmp_path / "u8.npz")["observation.image"],
                          load_episodes(npz)["observation.image"])


def test_an_episodes_subset_reads_its_own_frames(toy, tmp_path):
    """episodes=[1, 3, 4]: meta.episodes still lists all six with absolute bounds; the file holds the
    three chosen, renumbered 0, 1, 2, frame for frame."""
    npz, root, _ = toy
    E.from_lerobot(LeRobotDataset("local/toy", root=root, episodes=[4, 1, 3]), str(tmp_path / "sub.npz"),
                   log=lambda m: None)
    a = load_episodes(npz)
    b = load_episodes(tmp_path / "sub.npz")
    rows = np.flatnonzero(np.isin(a["episode_index"], [1, 3, 4]))
    for k in ("observation.image", "observation.state", "action", "task", "frame_index"):
        assert np.array_equal(a[k][rows], b[k]), k
    assert np.array_equal(np.unique(b["episode_index"]), [0, 1, 2])


def test_a_dataset_opened_with_delta_timestamps_is_refused_with_the_fix(toy, tmp_path):
    _, root, _ = toy
    with pytest.raises(ValueError, match="without delta_timestamps"):
        E.from_lerobot(chunk_dataset(root), str(tmp_path / "x.npz"), log=lambda m: None)


# ---- normalization: one owner
# --------------------------------------------------------------------------------
@pytest.mark.parametrize("arrives", [None, "MIN_MAX", "MEAN_STD"])
@pytest.mark.parametrize("declared", [None, "MIN_MAX", "MEAN_STD"])
def test_behind_lerobots_real_normalizer_every_declaration_is_right_or_an_error(toy, arrives, declared):
    """policy.TBDPolicy outside the plugin, set_stats(meta.stats, normalized_by=declared), behind the real
    NormalizerProcessorStep in mode `arrives` (None: raw values): only the matching declaration trains, and
    it trains silently. Two of these once passed silently with 7 and 19 of 64 bins used."""
    _, root, _ = toy
    ds = chunk_dataset(root)
    batch = training_batch(root)
    if arrives is not None:
        features = {k: f for k, f in make_cfg(ds).input_features.items() if not k.startswith("observation.g")}
        features["action"] = make_cfg(ds).output_features["action"]
        step = NormalizerProcessorStep(features=features, stats=ds.meta.stats,
                                       norm_map={"STATE": NormalizationMode(arrives),
                                                 "ACTION": NormalizationMode(arrives),
                                                 "VISUAL": NormalizationMode.IDENTITY})
        batch = transition_to_batch(step(batch_to_transition(batch)))
    cfg, g = make_cfg(ds).model_config()                  # the dataset's: the grounding part on
    grounding = Grounding(g, cfg)
    policy = TBDPolicy(TBDVLA(cfg, tokenizer=grounding.tokenizer), grounding)
    policy.set_stats(ds.meta.stats, normalized_by=declared)
    if declared == arrives:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            policy(batch)
    else:
        with pytest.raises(ValueError, match="set_stats"):
            policy(batch)


def make_cfg(ds):
    """The plugin's config with the dataset's features, as make_policy fills it in."""
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.configs.types import FeatureType
    features = dataset_to_policy_features(ds.meta.features)
    action = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in features.items() if k not in action}
    return TBDVLAConfig(device="cpu", output_features=action, input_features=inputs)


def test_inside_lerobot_the_processors_normalize_and_the_model_bins_what_arrives(toy):
    """make_policy: the model's own ranges are [-1, 1] (one set of ranges, the processors'); the
    preprocessed batch trains; the same batch raw, without the preprocessor, is refused, naming the raw
    space; the grounding labels pass the normalizer untouched and turn the grounding part on."""
    _, root, _ = toy
    ds = chunk_dataset(root)
    cfg = TBDVLAConfig(device="cpu")
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    m = policy.runtime.model
    for buf in (m.state_lo, m.action_lo):
        assert torch.equal(buf, -torch.ones_like(buf))
    for buf in (m.state_hi, m.action_hi):
        assert torch.equal(buf, torch.ones_like(buf))
    assert cfg.goal_query and cfg.agent_query and cfg.ground_colours == ["red", "green", "blue", "yellow"]
    assert set(cfg.words) >= {"reach", "the", "target"}
    batch = training_batch(root)
    processed = pre(batch)
    assert torch.equal(processed["observation.ground.goal"], batch["observation.ground.goal"])
    assert processed["action"].abs().max() <= 1 + 1e-6
    assert not torch.equal(processed["action"], batch["action"])
    loss, logs = policy(processed)
    assert torch.isfinite(loss) and "ground_loss" in logs
    with pytest.raises(ValueError, match="normalized_by=None"):
        policy(batch)


def test_the_postprocessor_returns_actions_in_the_datasets_units(toy):
    """The policy acts in [-1, 1]; the postprocessor maps that back through the dataset's MIN_MAX stats,
    per dimension, [N, D_a] on the CPU. Kills: a postprocessor without the unnormalizer (actions stay in
    [-1, 1], far outside the toy's small steps), or one that unnormalizes with the state's statistics."""
    _, root, _ = toy
    ds = chunk_dataset(root)
    cfg = TBDVLAConfig(device="cpu")
    policy = make_policy(cfg, ds_meta=ds.meta).eval()
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(training_batch(root, n=4))
    with torch.no_grad():
        normalized = policy.select_action(batch)
    action = post(normalized)
    lo, hi = (torch.as_tensor(ds.meta.stats["action"][k], dtype=torch.float32) for k in ("min", "max"))
    assert action.shape == (4, 2) and action.device.type == "cpu" and normalized.abs().max() <= 1
    torch.testing.assert_close(action, (normalized + 1) / 2 * (hi - lo) + lo)
    assert ((action >= lo - 1e-6) & (action <= hi + 1e-6)).all()


def test_in_training_instructions_are_re_pointed_as_train_py_does_and_at_inference_never(toy):
    """repoint_frac=1: every sample whose scene holds another target gets that target's colour word,
    its goal label moved there and every action padded (grounding loss only); in eval mode, none."""
    _, root, _ = toy
    ds = chunk_dataset(root)
    cfg = TBDVLAConfig(device="cpu", repoint_frac=1.0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    batch = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)[0](training_batch(root))
    out = policy.train().repointed(batch)
    moved = [i for i in range(32) if out["task"][i] != batch["task"][i]]
    assert len(moved) >= 16
    xy = batch["observation.ground.xy"].view(32, -1, 2)
    for i in moved:
        colour = next(w for w in out["task"][i].split() if w in cfg.ground_colours)
        assert torch.equal(out["observation.ground.goal"][i], xy[i, cfg.ground_colours.index(colour)])
        assert out["action_is_pad"][i].all()
    assert not batch["action_is_pad"][moved].all()                     # the caller's batch is unchanged
    calls = []
    policy.repointed = lambda b: calls.append(1) or b
    with torch.no_grad():
        policy.eval().forward(batch)
        assert calls == []                                              # eval mode re-points nothing
        policy.train().forward(batch)
        assert calls == [1]


def test_without_grounding_labels_the_policy_trains_without_the_grounding_part(toy, tmp_path):
    npz, _, _ = toy
    a = load_episodes(npz)
    plain = {k: v for k, v in a.items() if not k.startswith("ground.")}
    E.write_episodes(tmp_path / "plain.npz", plain)
    to_lerobot(str(tmp_path / "plain.npz"), str(tmp_path / "plain"), "local/plain", log=lambda m: None)
    ds = LeRobotDataset("local/plain", root=str(tmp_path / "plain"),
                        delta_timestamps={"action": [i / 10 for i in range(16)]})
    cfg = TBDVLAConfig(device="cpu")
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8)))
    loss, logs = policy(pre(batch))
    assert not cfg.goal_query and not cfg.ground_colours
    assert "ground_loss" not in logs and torch.isfinite(loss)
    off = TBDVLAConfig(device="cpu", grounding="off")                 # the labels there, the part off
    make_policy(off, ds_meta=chunk_dataset(toy[1]).meta)
    assert not off.goal_query and set(off.words) >= {"reach", "target"}


# ---- lerobot-train, from_pretrained, select_action
# -----------------------------------------------------------
def test_lerobot_train_trains_it_and_the_checkpoint_loads_and_acts_in_reach2d(toy):
    """lerobot-train's checkpoint reloads with default arguments and acts; policy.py's and sample.py's
    readers refuse it by name (LeRobot's folder), as the plugin refuses the project's own formats."""
    _, root, d = toy
    out = d / "run"
    cmd = ["lerobot-train", "--policy.type=tbd_vla", "--dataset.repo_id=local/toy", f"--dataset.root={root}",
           "--steps=20", "--batch_size=8", "--policy.device=cpu", "--policy.push_to_hub=false",
           "--wandb.enable=false", "--num_workers=0", f"--output_dir={out}", "--save_freq=20",
           "--eval_freq=0", "--log_freq=10", "--policy.d_model=32", "--policy.n_layer=1"]
    r = subprocess.run([os.path.join(os.path.dirname(sys.executable), cmd[0])] + cmd[1:], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "step:20" in r.stdout + r.stderr and "loss:" in r.stdout + r.stderr
    saved = out / "checkpoints" / "last" / "pretrained_model"
    sys.path.insert(0, os.path.join(ROOT, "lerobot_plugin"))
    from evaluate import evaluate, load
    runner = load(str(saved))
    assert isinstance(runner.policy, TBDVLAPolicy) and runner.policy.config.d_model == 32
    assert runner.policy.config.goal_query and runner.policy.config.words       # the reload needs no dataset
    wins, success = evaluate(runner, [0, 1], max_steps=12)                      # acts, step by step
    assert len(success) == 2
    from data.reach2d import Reach2D
    obs = Reach2D().reset(5)
    batch = {"observation.image": torch.from_numpy(obs["observation.image"])[None],
             "observation.state": torch.from_numpy(obs["observation.state"])[None], "task": [obs["task"]]}
    runner.reset()
    a = runner.select_action(batch)
    runner.reset()
    assert a.shape == (1, 2) and torch.isfinite(a).all() and torch.equal(a, runner.select_action(batch))
    again = TBDVLAPolicy.from_pretrained(str(saved))
    assert_same_policy(runner.policy, again)
    # the other readers refuse this LeRobot folder by name, and the plugin the project's own formats
    from tbd_checkpoint import load_checkpoint
    for reader in (load_checkpoint, TBDPolicy.from_pretrained):
        with pytest.raises(ValueError, match="TBDVLAPolicy.from_pretrained"):
            reader(str(saved))
    r = subprocess.run([sys.executable, "sample.py", f"--ckpt={saved}", "--episodes=1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "TBDVLAPolicy.from_pretrained" in r.stderr, r.stderr[-2000:]
    runner.policy.runtime.save_pretrained(str(d / "own"))
    with pytest.raises(ValueError, match="policy.TBDPolicy.from_pretrained"):
        TBDVLAPolicy.from_pretrained(str(d / "own"))
    assert TBDPolicy.from_pretrained(str(d / "own")).options == runner.policy.runtime.options


def assert_same_policy(a, b):
    """Every config field and every tensor of the state dict, by key (a zip would stop at the shorter)."""
    from dataclasses import fields
    assert {f.name: getattr(a.config, f.name) for f in fields(a.config)} == \
        {f.name: getattr(b.config, f.name) for f in fields(b.config)}
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_save_pretrained_and_from_pretrained_give_back_every_field_and_tensor(toy, tmp_path):
    """A policy made from the dataset (vocabulary, grounding part, colours written into its config), with
    weights moved off their initial values, saved and loaded with default arguments: the same config,
    field by field, and the same state dict, key by key. Kills: a config field the dataset fills (the
    vocabulary, the grounding flags) that is not written back, so the reload builds another model."""
    _, root, _ = toy
    policy = make_policy(TBDVLAConfig(device="cpu"), ds_meta=chunk_dataset(root).meta)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p))
    policy.save_pretrained(str(tmp_path / "saved"))
    assert_same_policy(policy, TBDVLAPolicy.from_pretrained(str(tmp_path / "saved")))
