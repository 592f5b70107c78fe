"""policy.py as a LeRobot user meets it: images of any layout and size, several cameras, dataset_stats and
their guard, action_is_pad, the methods of PreTrainedPolicy, save_pretrained / from_pretrained, and errors
that name the fix."""
import warnings

import pytest
import torch
from hypothesis import given, settings, strategies as st

from conftest import batch_loss, decode, grounded, make_model, prefix_of
from policy import TBDPolicy, lerobot_ranges, prepare_image, task_words
from tbd_grounding import GroundingConfig, grounded_layout
from tbd_vla import TBDConfig, TBDVLA
from tbd_vla import normalize

CAMS = ("top", "wrist")
TASKS = ["pick up the red cube", "open the drawer", "put the cube in the drawer"]


def lerobot_model(cameras=CAMS):
    """The paper's prompt: a LeRobot dataset has no grounding labels (where the target is)."""
    return make_model(cameras=cameras, goal_query=False, goal_offset=False, ground_colours=())


def lerobot_batch(cfg, n=3, size=(96, 96), seed=0, cameras=CAMS):
    """A batch as LeRobot builds it: float [N, 3, H, W] images in [0, 1] per camera, a chunk of actions with
    the
    steps past the episode's end marked in action_is_pad, and task strings."""
    g = torch.Generator().manual_seed(seed)
    pad = torch.arange(cfg.H_p)[None] >= torch.tensor([cfg.H_p, 5, 11][:n])[:, None]     # episodes end early
    return {**{f"observation.images.{c}": torch.rand(n, 3, *size, generator=g) for c in cameras},
            "observation.state": torch.rand(n, cfg.D_s, generator=g) * 2 - 1,
            "action": torch.rand(n, cfg.H_p, cfg.D_a, generator=g) * 0.4 - 0.2, "action_is_pad": pad,
            "task": ["reach the red target", "reach the blue target", "reach the target"][:n]}


def robot_stats(D_s=14, D_a=7):
    """LeRobot's dataset_stats of a robot whose joints are in degrees."""
    return {"observation.state": {"min": torch.full((D_s,), -180.0), "max": torch.full((D_s,), 180.0),
                                  "mean": torch.zeros(D_s), "std": torch.full((D_s,), 60.0)},
            "action": {"min": torch.full((D_a,), -150.0), "max": torch.full((D_a,), 150.0),
                       "mean": torch.zeros(D_a), "std": torch.full((D_a,), 50.0)}}


def robot_batch(cfg, n=4, seed=0):
    """A bimanual robot's batch: two cameras of different sizes (uint8 channels-first, as LeRobot's
    return_uint8 gives them, and float), 14-dim state and 7-dim actions in degrees, padded steps, 3 tasks."""
    g = torch.Generator().manual_seed(seed)
    state = (torch.rand(n, 14, generator=g) * 2 - 1) * 170
    task = torch.arange(n) % 3                                          # each task has its plan: [N, H_p, 7]
    action = 70.0 * (task - 1)[:, None, None] + 2.0 * torch.arange(cfg.H_p)[:, None] + 5.0 * torch.arange(7)
    return {"observation.images.top": torch.randint(0, 256, (n, 3, 48, 64), generator=g, dtype=torch.uint8),
            "observation.images.wrist": torch.rand(n, 3, 24, 24, generator=g),
            "observation.state": state, "action": action,
            "action_is_pad": torch.arange(cfg.H_p)[None] >= torch.tensor([16, 9, 16, 4][:n])[:, None],
            "task": [TASKS[i % 3] for i in range(n)]}


def robot_policy(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = TBDConfig(D_s=14, D_a=7, cameras=CAMS, words=task_words(TASKS), d_model=32, n_layer=2,
                    n_head=2, N_b=32)
    policy = TBDPolicy(TBDVLA(cfg), **kw)
    policy.set_stats(robot_stats())
    return policy


def observation(batch):
    return {k: v for k, v in batch.items() if k.startswith("observation.") or k == "task"}


# ---- images and cameras
# -------------------------------------------------------------------------------------
def test_uint8_channels_last_uint8_channels_first_and_float_images_give_the_same_chunk(model, obs):
    chw = obs["observation.image"].permute(0, 3, 1, 2)
    a = decode(model, obs, horizon=16)
    for image in (chw, chw.float() / 255):
        b = decode(model, {**obs, "observation.image": image}, horizon=16)
        assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])


@settings(max_examples=10)
@given(st.integers(1, 3), st.integers(0, 100))
def test_an_image_of_another_size_is_resized_at_the_input(factor, seed):
    """A 32 x 32 image blown up factor times (each pixel a factor x factor square) is resized back to
    itself."""
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(seed))
    big = x.repeat_interleave(factor, 2).repeat_interleave(factor, 3)
    torch.testing.assert_close(prepare_image(big, 32), x, atol=1e-5, rtol=0)
    wide = prepare_image(torch.rand(2, 3, 24, 40), 32)                    # not square: resized too
    assert wide.shape == (2, 3, 32, 32) and wide.dtype == torch.float32


def test_an_image_of_another_aspect_ratio_is_padded_to_a_centred_square_unless_squashed():
    """A white 16 x 32 image becomes 32 x 32 with black bands of 8 rows above and below (the aspect
    ratio kept, as LeRobot's VLAs pad); fit='squash' stretches it to all white; a tall one pads the
    sides."""
    white = torch.ones(1, 3, 16, 32)
    want = torch.zeros(1, 3, 32, 32)
    want[:, :, 8:24] = 1
    assert torch.equal(prepare_image(white, 32), want)
    assert torch.equal(prepare_image(white, 32, fit="squash"), torch.ones(1, 3, 32, 32))
    tall = prepare_image(torch.ones(1, 3, 64, 32), 32)                   # padded to 64 x 64, then halved
    assert torch.equal(tall[0, 0, :, :8], torch.zeros(32, 8)) and torch.equal(tall[0, 0, :, 8:24],
                                                                              torch.ones(32, 16))
    with pytest.raises(ValueError, match="fit='crop' is not one of"):
        prepare_image(white, 32, fit="crop")


def test_two_cameras_double_the_visual_span_and_the_layout_follows():
    one = make_model()
    two = make_model(cameras=CAMS)
    V = one.spans["visual"].stop
    assert two.spans["visual"] == slice(0, 2 * V) and two.P == one.P + V
    assert two.attn_mask.shape == (two.P + 2 * two.K * two.B,) * 2
    g = GroundingConfig(ground_colours=("red", "blue"), goal_query=True, goal_offset=True)
    assert sum(n for _, n in grounded_layout(two.cfg, g)) == two.P
    assert two.camera.shape == (2, two.cfg.d_model) and not hasattr(one, "camera")


@pytest.mark.parametrize("cameras", [(), ("top",), CAMS])
def test_the_cache_is_exact_with_one_or_two_cameras(cameras):
    model = lerobot_model(cameras)
    batch = lerobot_batch(model.cfg, cameras=cameras or ("x",))
    obs = observation(batch)
    if not cameras:
        obs["observation.image"] = obs.pop("observation.images.x")
    a = decode(model, obs, horizon=12, n_d=2)
    b = decode(model, obs, horizon=12, n_d=2, use_cache=False)
    assert torch.equal(a["tokens"], b["tokens"])
    for la, lb in zip((t["logits"] for t in a["trace"]), (t["logits"] for t in b["trace"])):
        torch.testing.assert_close(la, lb, atol=1e-5, rtol=1e-5)


def test_each_camera_is_told_apart_by_its_embedding():
    """Swapping the two cameras' images changes the prefix: the shared encoder alone could not tell them
    apart."""
    model = lerobot_model()
    batch = lerobot_batch(model.cfg)
    swapped = {**batch, "observation.images.top": batch["observation.images.wrist"],
               "observation.images.wrist": batch["observation.images.top"]}
    a = prefix_of(model, batch)
    b = prefix_of(model, swapped)
    V = model.spans["visual"].stop // 2
    torch.testing.assert_close(a[:, :V] - model.camera[0], b[:, V:2 * V] - model.camera[1])   # same encoder
    assert not torch.allclose(a[:, :2 * V], b[:, :2 * V])


def test_a_missing_camera_is_named():
    model = lerobot_model()
    batch = lerobot_batch(model.cfg)
    del batch["observation.images.wrist"]
    with pytest.raises(ValueError, match="observation.images.wrist"):
        batch_loss(model, batch)


# ---- statistics
# ---------------------------------------------------------------------------------------------
def test_dataset_stats_set_the_min_and_max_of_each_feature():
    policy = TBDPolicy(*grounded(make_model()))
    s_lo, s_hi, a_lo, a_hi = [-1.0, -2, -3, -4], [1.0, 2, 3, 4], [-0.5, -0.4], [0.5, 0.6]
    policy.set_stats({"observation.state": {"min": torch.tensor(s_lo), "max": torch.tensor(s_hi),
                                            "mean": 0, "std": 1},
                      "action": {"min": a_lo, "max": a_hi}})
    for name, want in zip(("state_lo", "state_hi", "action_lo", "action_hi"), (s_lo, s_hi, a_lo, a_hi)):
        assert getattr(policy.model, name).tolist() == pytest.approx(want)
    for bad, msg in (({"action": {"min": a_lo, "max": a_hi}}, "observation.state"),
                     ({"observation.state": {"min": s_lo[:2], "max": s_hi[:2]},
                       "action": {"min": a_lo, "max": a_hi}},
                      "shape"),
                     ({"observation.state": {"min": s_hi, "max": s_lo}, "action": {"min": a_lo, "max": a_hi}},
                      "exceeds")):
        with pytest.raises(ValueError, match=msg):
            policy.set_stats(bad)
    with pytest.raises(ValueError, match="mean"):                       # MEAN_STD needs the mean and std
        policy.set_stats({"observation.state": {"min": s_lo, "max": s_hi},
                          "action": {"min": a_lo, "max": a_hi}},
                         normalized_by="MEAN_STD")


@settings(max_examples=20)
@given(st.integers(0, 1000), st.sampled_from(["MEAN_STD", "MIN_MAX"]))
def test_behind_lerobots_normalizer_the_tokens_are_those_of_the_raw_values(seed, mode):
    """Oracle: LeRobot's normalizer maps x to (x - mean) / (std + eps) or to 2 (x - min) / (max - min) - 1.
    With
    normalized_by=mode the model's MinMax of the normalized x is its MinMax of the raw x under raw stats."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.rand(5, generator=g) * -100
    hi = lo + 1 + torch.rand(5, generator=g) * 200
    stats = {"observation.state": {"min": lo, "max": hi, "mean": (lo + hi) / 2 + torch.rand(5, generator=g),
                                   "std": 1 + torch.rand(5, generator=g) * 30},
             "action": {"min": lo[:2], "max": hi[:2], "mean": lo[:2], "std": torch.ones(2)}}
    x = lo + (hi - lo) * torch.rand(64, 5, generator=g)
    s = stats["observation.state"]
    arrives = (x - s["mean"]) / (s["std"] + 1e-8) if mode == "MEAN_STD" else 2 * (x - lo) / (hi - lo) - 1
    raw = lerobot_ranges(stats)
    behind = lerobot_ranges(stats, normalized_by=mode)
    torch.testing.assert_close(normalize(arrives, behind[0], behind[1]), normalize(x, raw[0], raw[1]),
                               atol=1e-4, rtol=0)


def test_a_model_whose_statistics_were_never_set_is_refused_with_the_fix():
    policy = TBDPolicy(lerobot_model())
    policy.model.stats_set.fill_(False)                   # as TBDVLA(cfg) comes
    batch = lerobot_batch(policy.model.cfg)
    for call in (lambda: policy(batch), lambda: policy.select_action(observation(batch)),
                 lambda: policy.predict_action_chunk(observation(batch))):
        with pytest.raises(ValueError, match=r"never set.*set_stats\(dataset.meta.stats\).*normalized_by"):
            call()
    assert not bool(TBDVLA(policy.model.cfg).stats_set)


def test_raw_values_behind_raw_statistics_train_silently_and_mismatches_do_not():
    """Raw degrees with raw stats: no warning. Values mostly outside the range (stats of normalized data,
    raw values in) raise with the share; z-scores declared raw raise, naming MEAN_STD, the space they
    fit; values in a sliver of the range that fit no other space warn."""
    policy = robot_policy()
    batch = robot_batch(policy.model.cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy(batch)
    policy.set_stats(robot_stats(), normalized_by="MEAN_STD")            # says normalized, gets degrees
    with pytest.raises(ValueError, match=r"\d+% of the batch's observation.state values lie outside"):
        policy(batch)
    policy.set_stats(robot_stats())                                       # says raw, gets z-scores
    z = {**batch, "observation.state": batch["observation.state"] / 60, "action": batch["action"] / 50}
    with pytest.raises(ValueError, match=r"action values span 1.1% of the range normalized_by=None.*"
                                         r"normalized_by='MEAN_STD'\)"):
        policy(z)
    minmax_only = {k: {q: v[q] for q in ("min", "max")} for k, v in robot_stats().items()}
    policy.set_stats(minmax_only)                                         # no other space to fit
    with pytest.warns(UserWarning, match=r"span \d+\.\d% of it"):
        policy(z)


@pytest.mark.parametrize("arrives", [None, "MIN_MAX", "MEAN_STD"])
@pytest.mark.parametrize("declared", [None, "MIN_MAX", "MEAN_STD"])
def test_every_declared_and_actual_normalization_is_right_or_an_error(arrives, declared):
    """LeRobot's normalizer, as its formulas read ((x - mean) / (std + eps); 2 (x - min) / (max - min
    + eps) - 1), in front of set_stats(stats, normalized_by=declared): the declaration that matches
    trains silently, every other one raises. Raw values as small as the toy's (within [-0.12, 0.12],
    so that MIN_MAX's [-1, 1] holds them, in a sliver: the case that used 7 of 64 bins silently)."""
    policy = robot_policy()
    batch = robot_batch(policy.model.cfg)
    raw = {"observation.state": batch["observation.state"] / 1500, "action": batch["action"] / 1000}
    stats = {k: {"min": v.flatten(0, -2).amin(0), "max": v.flatten(0, -2).amax(0),
                 "mean": v.flatten(0, -2).mean(0), "std": v.flatten(0, -2).std(0)} for k, v in raw.items()}
    moved = {}
    for k, v in raw.items():
        s = stats[k]
        moved[k] = {None: v, "MEAN_STD": (v - s["mean"]) / (s["std"] + 1e-8),
                    "MIN_MAX": 2 * (v - s["min"]) / (s["max"] - s["min"] + 1e-8) - 1}[arrives]
    policy.set_stats(stats, normalized_by=declared)
    if declared == arrives:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            policy({**batch, **moved})
    else:
        with pytest.raises(ValueError, match="set_stats"):
            policy({**batch, **moved})


# ---- the batch, and messages that name the fix
# --------------------------------------------------------------
def test_a_batch_without_an_action_chunk_names_delta_timestamps():
    policy = robot_policy()
    batch = robot_batch(policy.model.cfg)
    with pytest.raises(ValueError,
                       match=r"no 'action'.*delta_timestamps=\{'action': \[i / fps for i in range\(16\)\]\}"):
        policy(observation(batch))
    with pytest.raises(ValueError, match=r"action is \[4, 7\], not a chunk.*delta_timestamps"):
        policy({**batch, "action": batch["action"][:, 0]})


def test_a_task_longer_than_max_text_names_the_option():
    policy = robot_policy()
    batch = robot_batch(policy.model.cfg)
    long_task = " ".join(["pick"] * 17)
    with pytest.raises(ValueError, match=r"17 words, more than TBDConfig.max_text=12"):
        policy({**batch, "task": [long_task] * 4})


def test_task_words_is_the_vocabulary_of_the_tasks():
    assert task_words(TASKS) == ("cube", "drawer", "in", "open", "pick", "put", "red", "the", "up")
    model = TBDVLA(TBDConfig(words=task_words(TASKS)))
    # none unknown
    assert all(i >= model.cfg.unknown_buckets for t in TASKS for i in model.tok.encode_text(t))


# ---- PreTrainedPolicy's methods
# -----------------------------------------------------------------------------
def test_forward_select_action_and_predict_action_chunk_have_lerobots_shapes():
    policy = robot_policy()
    batch = robot_batch(policy.model.cfg)
    loss, logs = policy(batch)                                            # forward(batch) -> (loss, dict)
    assert loss.ndim == 0 and torch.isfinite(loss) and isinstance(logs["action_loss"], float)
    per_sample, _ = policy(batch, reduction="none")
    assert per_sample.shape == (4,) and torch.isfinite(per_sample).all()
    obs = observation(batch)
    chunk = policy.predict_action_chunk(obs)
    assert chunk.shape == (4, 16, 7)                                      # the whole chunk
    assert policy.predict_action_chunk(obs, horizon=5).shape == (4, 5, 7)
    first = policy.select_action(obs)
    assert first.shape == (4, 7) and len(policy.queue) == policy.H_a - 1
    torch.testing.assert_close(first, chunk[:, 0])                        # the queue serves the same chunk
    single = {k: v[0] for k, v in obs.items()}
    policy.reset()
    assert policy.queue == [] and policy.select_action(single).shape == (7,)


def test_lerobots_keywords_are_honoured_or_named():
    """predict_action_chunk(inference_delay=d, prev_chunk_left_over=...) is hard in-painting of the
    left-over chunk's first d actions: the same chunk as decode_chunk(frozen=their bins); noise,
    execution_horizon and unknown keywords are errors that name them; None is no keyword."""
    policy = robot_policy()
    obs = observation(robot_batch(policy.model.cfg))
    m = policy.model
    assert torch.equal(policy.predict_action_chunk(obs, noise=None), policy.predict_action_chunk(obs))
    left = policy.predict_action_chunk(obs)[:, 5:]                        # the rest of an older chunk
    got = policy.predict_action_chunk(obs, inference_delay=3, prev_chunk_left_over=left)
    bins = ((normalize(left[:, :3], m.action_lo, m.action_hi) + 1) / 2 * m.cfg.N_b).floor().long()
    want = decode(m, obs, horizon=16, frozen=bins.clamp(0, m.cfg.N_b - 1).flatten(1))
    assert torch.equal(got, want["actions"])
    for kw, name in ((dict(noise=torch.zeros(4, 16, 7)), "noise"), (dict(execution_horizon=8),
                     "execution_horizon"), (dict(temperature_of_the_room=2), "temperature_of_the_room")):
        with pytest.raises(ValueError, match=f"cannot honour.*{name}"):
            policy.predict_action_chunk(obs, **kw)
    with pytest.raises(ValueError, match=r"prev_chunk_left_over \[N, >= 3, D_a\]"):
        policy.predict_action_chunk(obs, inference_delay=3)
    assert policy.select_action(obs, noise=None).shape == (4, 7)
    with pytest.raises(ValueError, match=r"select_action cannot honour \['inference_delay'\]"):
        policy.select_action(obs, inference_delay=2)


def test_last_chunk_tells_what_select_action_planned():
    """The evaluator's view of the policy, through its methods: a new chunk every H_a actions, its
    queued actions the ones served, and the passes it took."""
    policy = robot_policy()
    obs = observation(robot_batch(policy.model.cfg))
    assert policy.last_chunk() is None
    served = []
    chunks = []
    for _ in range(2 * policy.H_a):
        before = policy.last_chunk()
        served.append(policy.select_action(obs))
        if policy.last_chunk() is not before:
            chunks.append(policy.last_chunk())
    assert len(chunks) == 2
    for i, chunk in enumerate(chunks):
        start = chunk["start"]
        torch.testing.assert_close(torch.stack(served[i * policy.H_a:(i + 1) * policy.H_a], 1),
                                   chunk["actions"][:, start:start + policy.H_a])
        assert chunk["passes"] == len(chunk["trace"]) > 0
    policy.reset()
    assert policy.last_chunk() is None


def test_reduction_none_gives_each_samples_own_loss():
    """Sample i's loss under reduction='none' is the loss of a batch of sample i alone (same masks)."""
    model = lerobot_model().train()
    batch = lerobot_batch(model.cfg)
    per_sample = batch_loss(model, batch, reduction="none",
                            generator=torch.Generator().manual_seed(4))["loss"]
    g = torch.Generator().manual_seed(4)
    mean = batch_loss(model, batch, generator=g)["loss"]
    assert per_sample.shape == (3,) and per_sample.min() < mean < per_sample.max()
    model.cfg.p_full = 1.0                                # every block fully masked: no draw depends on N
    everything = {**batch, "action_is_pad": torch.zeros(3, model.cfg.H_p, dtype=torch.bool)}
    per_sample = batch_loss(model, everything, reduction="none")["loss"]
    for i in range(3):
        alone = {k: v[i:i + 1] for k, v in everything.items()}
        torch.testing.assert_close(batch_loss(model, alone)["loss"], per_sample[i], atol=1e-5, rtol=1e-5)


def test_get_optim_params_decays_the_matrices_only_and_covers_every_parameter():
    policy = robot_policy()
    decay, rest = policy.get_optim_params(weight_decay=0.03)
    assert decay["weight_decay"] == 0.03 and rest["weight_decay"] == 0.0
    assert all(p.dim() >= 2 for p in decay["params"]) and all(p.dim() < 2 for p in rest["params"])
    ids = [id(p) for p in decay["params"] + rest["params"]]
    assert sorted(ids) == sorted(id(p) for p in policy.parameters()) and len(set(ids)) == len(ids)


def test_save_pretrained_and_from_pretrained_give_a_policy_that_acts_the_same(tmp_path):
    policy = robot_policy(H_a=4, latency=2, rtc="naive", temperature=1.0, decoding="mode")
    policy.save_pretrained(tmp_path / "policy")
    loaded = TBDPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.options == policy.options and loaded.model.cfg == policy.model.cfg
    obs = observation(robot_batch(policy.model.cfg))
    a = [policy.select_action(obs) for _ in range(9)]                     # re-plans, sampling from the seed
    b = [loaded.select_action(obs) for _ in range(9)]
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    raw = torch.load(tmp_path / "policy" / "model.pt", weights_only=True)
    assert bool(raw["stats_set"]) and torch.equal(raw["action_hi"], torch.full((7,), 150.0))


def test_from_pretrained_refuses_weights_that_do_not_match_the_config(tmp_path):
    robot_policy().save_pretrained(tmp_path)
    TBDPolicy(TBDVLA(TBDConfig(D_s=14, D_a=6, cameras=CAMS))).save_pretrained(tmp_path / "other")
    (tmp_path / "model.pt").write_bytes((tmp_path / "other" / "model.pt").read_bytes())
    with pytest.raises(ValueError, match="does not match"):
        TBDPolicy.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="config.json"):
        TBDPolicy.from_pretrained(tmp_path / "nowhere")


def test_training_on_a_robots_batches_lowers_the_loss():
    """End to end, as a LeRobot user trains: 2 cameras of different sizes, 14-dim state, 7-dim action in
    degrees,
    padded steps, 3 tasks; 50 AdamW steps over the policy's own groups lower the loss."""
    policy = robot_policy().train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    batches = [robot_batch(policy.model.cfg, seed=s) for s in range(4)]
    losses = []
    for step in range(50):
        loss, _ = policy(batches[step % 4])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    early = sum(losses[:8]) / 8
    late = sum(losses[-8:]) / 8
    assert late < early - 0.3, (early, late)          # on the way from log(N_b) to the soft targets' entropy


def test_padded_steps_carry_no_loss_and_are_never_read():
    """The loss does not depend on what the padded steps hold (even NaN). Mutation check: the same change
    without action_is_pad does change the loss, so a loss that ignored the pad would fail here."""
    model = lerobot_model().train()
    batch = lerobot_batch(model.cfg)
    garbage = batch["action"].masked_fill(batch["action_is_pad"][..., None], float("nan"))
    other = batch["action"].masked_fill(batch["action_is_pad"][..., None], 0.19)
    loss = lambda b: batch_loss(model, b, generator=torch.Generator().manual_seed(3))["loss"]
    base = loss(batch)
    assert torch.equal(base, loss({**batch, "action": garbage})) and torch.equal(base,
                                                                                 loss({**batch,
                                                                                       "action": other}))
    unpadded = {k: v for k, v in batch.items() if k != "action_is_pad"}
    assert not torch.equal(loss(unpadded), loss({**unpadded, "action": other}))
    # only block 0 real
    ends = {**batch, "action_is_pad": (torch.arange(model.cfg.H_p) >= model.cfg.m).expand(3, -1)}
    per_block = batch_loss(model, ends, generator=torch.Generator().manual_seed(3))["block_loss"]
    assert per_block[0] > 0 and (per_block[1:] == 0).all()
    with pytest.raises(ValueError, match="action_is_pad"):
        loss({**batch, "action_is_pad": batch["action_is_pad"].int()})
