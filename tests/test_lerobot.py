"""LeRobot's conventions: float CHW images of any size, several cameras, dataset_stats, action_is_pad, and the
policy methods forward / select_action / predict_action_chunk / reset. The toy's own convention is unchanged."""
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings, strategies as st

from conftest import make_model, make_obs
from tbd_vla import TBDPolicy, prepare_image, prompt_layout

CAMS = ("top", "wrist")


def lerobot_model(cameras=CAMS):
    """The paper's prompt: a LeRobot dataset has no grounding labels (where the target is)."""
    return make_model(cameras=cameras, goal_query=False, goal_offset=False, ground_colours=())


def lerobot_batch(cfg, n=3, size=(96, 96), seed=0, cameras=CAMS):
    """A batch as LeRobot builds it: float [N, 3, H, W] images in [0, 1] per camera, a chunk of actions with the
    steps past the episode's end marked in action_is_pad, and task strings."""
    g = torch.Generator().manual_seed(seed)
    pad = torch.arange(cfg.H_p)[None] >= torch.tensor([cfg.H_p, 5, 11][:n])[:, None]     # episodes end early
    return {**{f"observation.images.{c}": torch.rand(n, 3, *size, generator=g) for c in cameras},
            "observation.state": torch.rand(n, cfg.D_s, generator=g) * 2 - 1,
            "action": torch.rand(n, cfg.H_p, cfg.D_a, generator=g) * 0.4 - 0.2, "action_is_pad": pad,
            "task": ["reach the red target", "reach the blue target", "reach the target"][:n]}


def test_uint8_channels_last_and_float_channels_first_images_give_the_same_chunk(model, obs):
    as_float = {**obs, "observation.image": obs["observation.image"].permute(0, 3, 1, 2).float() / 255}
    a, b = model.decode_chunk(obs, horizon=16), model.decode_chunk(as_float, horizon=16)
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])


@settings(deadline=None, max_examples=10)
@given(st.integers(1, 3), st.integers(0, 100))
def test_an_image_of_another_size_is_resized_at_the_input(factor, seed):
    """A 32 x 32 image blown up factor times (each pixel a factor x factor square) is resized back to itself."""
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(seed))
    big = x.repeat_interleave(factor, 2).repeat_interleave(factor, 3)
    torch.testing.assert_close(prepare_image(big, 32), x, atol=1e-5, rtol=0)
    wide = prepare_image(torch.rand(2, 3, 24, 40), 32)                    # not square: resized too
    assert wide.shape == (2, 3, 32, 32) and wide.dtype == torch.float32


def test_two_cameras_double_the_visual_span_and_the_layout_follows():
    one, two = make_model(), make_model(cameras=CAMS)
    V = one.spans["visual"].stop
    assert two.spans["visual"] == slice(0, 2 * V) and two.P == one.P + V
    assert two.attn_mask.shape == (two.P + 2 * two.K * two.B,) * 2
    assert prompt_layout(two.cfg)["placeholders"].stop == two.P
    assert two.camera.shape == (2, two.cfg.d_model) and not hasattr(one, "camera")


@pytest.mark.parametrize("cameras", [(), ("top",), CAMS])
def test_the_cache_is_exact_with_one_or_two_cameras(cameras):
    model = lerobot_model(cameras)
    batch = lerobot_batch(model.cfg, cameras=cameras or ("x",))
    obs = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    if not cameras:
        obs["observation.image"] = obs.pop("observation.images.x")
    a, b = model.decode_chunk(obs, horizon=12, n_d=2), model.decode_chunk(obs, horizon=12, n_d=2, use_cache=False)
    assert torch.equal(a["tokens"], b["tokens"])
    for la, lb in zip((t["logits"] for t in a["trace"]), (t["logits"] for t in b["trace"])):
        torch.testing.assert_close(la, lb, atol=1e-5, rtol=1e-5)


def test_each_camera_is_told_apart_by_its_embedding():
    """Swapping the two cameras' images changes the prefix: the shared encoder alone could not tell them apart."""
    model = lerobot_model()
    batch = lerobot_batch(model.cfg)
    swapped = {**batch, "observation.images.top": batch["observation.images.wrist"],
               "observation.images.wrist": batch["observation.images.top"]}
    a, b = model.embed_prefix(batch), model.embed_prefix(swapped)
    V = model.spans["visual"].stop // 2
    torch.testing.assert_close(a[:, :V] - model.camera[0], b[:, V:2 * V] - model.camera[1])   # same encoder
    assert not torch.allclose(a[:, :2 * V], b[:, :2 * V])


def test_a_missing_camera_is_named():
    model = lerobot_model()
    batch = lerobot_batch(model.cfg)
    del batch["observation.images.wrist"]
    with pytest.raises(ValueError, match="observation.images.wrist"):
        model.loss(batch)


def test_dataset_stats_in_lerobots_dict_set_the_same_ranges_as_four_vectors():
    a, b = make_model(), make_model()
    s_lo, s_hi, a_lo, a_hi = [-1.0, -2, -3, -4], [1.0, 2, 3, 4], [-0.5, -0.4], [0.5, 0.6]
    a.set_stats(s_lo, s_hi, a_lo, a_hi)
    b.set_stats({"observation.state": {"min": torch.tensor(s_lo), "max": torch.tensor(s_hi), "mean": 0, "std": 1},
                 "action": {"min": a_lo, "max": a_hi}})
    for name in ("state_lo", "state_hi", "action_lo", "action_hi"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    for bad, msg in (({"action": {"min": a_lo, "max": a_hi}}, "observation.state"),
                     ({"observation.state": {"min": s_lo[:2], "max": s_hi[:2]}, "action": {"min": a_lo, "max": a_hi}}, "shape"),
                     ({"observation.state": {"min": s_hi, "max": s_lo}, "action": {"min": a_lo, "max": a_hi}}, "exceeds")):
        with pytest.raises(ValueError, match=msg):
            b.set_stats(bad)


def test_padded_steps_carry_no_loss_and_are_never_read():
    """The loss does not depend on what the padded steps hold (even NaN). Mutation check: the same change
    without action_is_pad does change the loss, so a loss that ignored the pad would fail here."""
    model = lerobot_model().train()
    batch = lerobot_batch(model.cfg)
    garbage = batch["action"].masked_fill(batch["action_is_pad"][..., None], float("nan"))
    other = batch["action"].masked_fill(batch["action_is_pad"][..., None], 0.19)
    loss = lambda b: model.loss(b, generator=torch.Generator().manual_seed(3))["loss"]
    base = loss(batch)
    assert torch.equal(base, loss({**batch, "action": garbage})) and torch.equal(base, loss({**batch, "action": other}))
    unpadded = {k: v for k, v in batch.items() if k != "action_is_pad"}
    assert not torch.equal(loss(unpadded), loss({**unpadded, "action": other}))
    ends = {**batch, "action_is_pad": (torch.arange(model.cfg.H_p) >= model.cfg.m).expand(3, -1)}   # only block 0 real
    per_block = model.loss(ends, generator=torch.Generator().manual_seed(3))["block_loss"]
    assert per_block[0] > 0 and (per_block[1:] == 0).all()
    with pytest.raises(ValueError, match="action_is_pad"):
        loss({**batch, "action_is_pad": batch["action_is_pad"].int()})


def test_a_lerobot_batch_runs_through_forward_select_action_and_predict_action_chunk():
    model = lerobot_model()
    model.set_stats({"observation.state": {"min": [-1.0] * 4, "max": [1.0] * 4}, "action": {"min": [-0.2] * 2, "max": [0.2] * 2}})
    policy = TBDPolicy(model, H_a=8)
    batch = lerobot_batch(model.cfg)
    loss, logs = policy(batch)                                            # forward(batch) -> (loss, dict)
    assert loss.ndim == 0 and torch.isfinite(loss) and isinstance(logs["action_loss"], float)
    obs = {k: v for k, v in batch.items() if k.startswith("observation.") or k == "task"}
    chunk = policy.predict_action_chunk(obs)
    assert isinstance(chunk, torch.Tensor) and chunk.shape == (3, 8, 2)
    first = policy.select_action(obs)
    assert first.shape == (3, 2) and len(policy.queue) == 7
    torch.testing.assert_close(first, chunk[:, 0])                        # the queue serves the same chunk
    single = {k: v[0] if torch.is_tensor(v) else v[0] for k, v in obs.items()}
    policy.reset()
    assert policy.queue == [] and policy.select_action(single).shape == (2,)


def test_training_on_lerobot_batches_lowers_the_loss():
    torch.manual_seed(0)
    model = lerobot_model().train()
    policy = TBDPolicy(model)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    batches = [lerobot_batch(model.cfg, seed=s) for s in range(4)]
    losses = []
    for step in range(60):
        loss, _ = policy(batches[step % 4])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-8:]) / 8 < 0.8 * sum(losses[:8]) / 8
