"""Shared fixtures: a tiny untrained model and observation batches that fit it."""
import os
import sys

import pytest
import torch
from hypothesis import settings


sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import weakref  # noqa: E402

from policy import model_inputs, model_loss  # noqa: E402
from tbd_grounding import build_model, split_options  # noqa: E402
from tbd_variants import decoder_options  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# subprocesses (train.py, sample.py, torchrun) import the repo and use one thread, so runs are reproducible
ROOT_ENV = {**os.environ, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1"}

torch.set_num_threads(1)      # tests are many small passes; one thread avoids oversubscription

# Hypothesis: `--hypothesis-profile=ci` (the README's test command) draws the same examples every run; the
# deadline is per example, wide enough for a loaded 2-core machine, and still catches a hang.
settings.register_profile("ci", derandomize=True, deadline=20_000, print_blob=True)
settings.register_profile("dev", deadline=20_000)
settings.load_profile("dev")


GROUNDING = weakref.WeakKeyDictionary()     # the grounding part of each model make_model built


def grounding_of(model):
    return GROUNDING.get(model)


def grounded(model):
    """(model, its grounding part): TBDPolicy's first two arguments."""
    return model, grounding_of(model)


def decode(model, obs, horizon=None, frozen=None, generator=None, decoding=None, mode_window=3,
           temperature=0.0, soft=None, goal=None, **kw):
    """The chunk of an observation dict (policy.model_inputs turns it into the model's tensors): the
    variants' options as tbd_variants.decoder_options gives them, the grounding part's pass first."""
    options = decoder_options(model, frozen, generator, decoding, mode_window, temperature, soft)
    inputs = model_inputs(model, obs)
    g = grounding_of(model)
    if g is None:
        return model.decode_chunk(*inputs, horizon=horizon, **options, **kw)
    return g.decode_chunk(model, *inputs, horizon=horizon, goal=goal, **options, **kw)


def batch_loss(model, batch, **kw):
    """The loss of a batch dict (policy.model_loss unpacks it, with the model's grounding part)."""
    return model_loss(model, batch, grounding=grounding_of(model), **kw)


def goal_labels(model, goal):
    """The 'ground.*' labels of a goal answer [N, n_q]: the target's x y, then the agent's and the obstacle's
    where the model asks for them."""
    g = grounding_of(model).cfg
    keys = [k for k, on in (("ground.goal", True), ("ground.agent", g.agent_query),
                            ("ground.obstacle", g.obstacle_query)) if on]
    return {k: goal[:, 2 * i:2 * i + 2] for i, k in enumerate(keys)}


def prefix_of(model, obs, goal=None):
    """The prefix embeddings, the grounding answer teacher-forced to goal [N, n_q] (None: MASK there)."""
    images, state, tasks = model_inputs(model, obs)
    if grounding_of(model) is None:
        return model.embed_prefix(images, state, tasks)
    labels = {} if goal is None else goal_labels(model, goal)
    ids = grounding_of(model).prompt_ids(model, state, tasks, labels)
    return model.embed_prefix(images, state, tasks, ids)


def tiny_options(**kw):
    """A tiny model's TBDConfig and GroundingConfig fields, in one dict (tbd_grounding.build_model's)."""
    base = dict(d_model=32, n_layer=2, n_head=2, N_b=16, words=("reach", "the", "red", "blue", "target"),
                ground_colours=("red", "blue"), goal_query=True, goal_offset=True)
    return {**base, **kw}


def tiny_config(**kw):
    """The TBDConfig of tiny_options."""
    return split_options(tiny_options(**kw))[0]


def build(**options):
    """tbd_grounding.build_model, its grounding part recorded for decode and batch_loss."""
    model, grounding = build_model(options)
    GROUNDING[model] = grounding
    return model


def make_model(seed=0, **kw):
    torch.manual_seed(seed)
    model = build(**tiny_options(**kw)).eval()
    # An untrained model with a tied head gives every masked slot nearly the same logits (they are
    # dominated by the [MASK] embedding itself), so confidence ties would decide the commit order. The
    # behaviour tests need logits that depend clearly on the input: a separate random head, scaled up.
    with torch.no_grad():
        model.head.weight = torch.nn.Parameter(torch.randn_like(model.head.weight) * 0.4)
    # Non-trivial normalization statistics, different for state and actions, so that a dropped
    # denormalize or the state's ranges used for actions show up in every model-level test.
    c = model.cfg
    model.set_stats([-1.5] * c.D_s, [2.0] * c.D_s, [-0.3 - 0.1 * i for i in range(c.D_a)],
                    [0.2 + 0.1 * i for i in range(c.D_a)])
    return model


def make_obs(cfg, n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"observation.image": torch.randint(0, 256, (n, cfg.image_size, cfg.image_size, 3), generator=g,
                                               dtype=torch.uint8),
            "observation.state": torch.rand(n, cfg.D_s, generator=g) * 2 - 1,
            "task": ["reach the red target", "reach the blue target",
                     "reach the 红 target"][:n] + ["reach"] * max(0, n - 3)}


@pytest.fixture
def model():
    return make_model()


@pytest.fixture
def obs(model):
    return make_obs(model.cfg)


def load(path):
    """tbd_checkpoint.load_checkpoint -> (model, checkpoint), the model's grounding part recorded."""
    from tbd_checkpoint import load_checkpoint
    model, grounding, ckpt = load_checkpoint(path)
    GROUNDING[model] = grounding
    return model, ckpt
