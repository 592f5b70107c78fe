"""Evaluation-time perturbations of Reach2D, in the spirit of LIBERO-Plus: 8 types x 5 levels of severity.

The policy is trained on the clean world; these change only what it meets at evaluation. Level 0 is the
identity for every type. Each type is a small, pure function of the level and the episode seed:

    camera      the view is rotated, zoomed and shifted at render time (the geometry stays consistent)
    robot_init  the start is pushed out towards the arena's edge, beyond the demos' start region
    language    unseen phrasings, colour synonyms and typos
    light       brightness, contrast and colour gain
    background  unseen background colours, then a checker texture
    sensor      Gaussian noise, blur and JPEG artefacts on the policy's image only
    layout      a fourth target (one more distractor) and targets closer together
    phrasing    instructions in phrasings held out from training (data/augment.py), up to 11 words
"""
import numpy as np

from data import augment as A
from data import reach2d as R

TYPES = ("camera", "robot_init", "language", "light", "background", "sensor", "layout", "phrasing")
LEVELS = range(0, 6)
# unseen recombinations of the scenes' words (each well within the model's 12 instruction words)
UNSEEN_PHRASES = ("go to the {} dot", "touch the {} target", "reach the {} one", "move to the {} dot")
SYNONYMS = {"red": "ruby", "green": "lime", "blue": "navy", "yellow": "gold"}   # never seen in training


def camera_view(level):
    """(angle in radians, shift, zoom) of the camera; level 0 is the training view."""
    return (np.deg2rad(4.0 * level), (0.03 * level, -0.02 * level), 1.0 - 0.04 * level)


def push_start(start, level):
    """Move the start outwards, away from the centre: beyond the training starts ([-0.9, 0.9]^2) from level
    2."""
    return np.clip(start * (1 + 0.06 * level), -0.99, 0.99)


def _typo(word, rng):
    i = int(rng.integers(len(word) - 1))
    return word[:i] + word[i + 1] + word[i] + word[i + 2:]          # swap two neighbouring letters


def perturb_task(task, colour, level, seed):
    """The instruction at a language level: 1 an unseen phrasing, 2 a colour synonym, 3 a typo in the
    colour, 4 unseen phrasing + synonym, 5 unseen phrasing + typo."""
    if level == 0:
        return task
    rng = np.random.default_rng(seed)
    phrase = UNSEEN_PHRASES[int(rng.integers(len(UNSEEN_PHRASES)))]
    word = {1: colour, 2: SYNONYMS[colour], 3: _typo(colour, rng), 4: SYNONYMS[colour],
            5: _typo(colour, rng)}[level]
    return task.replace(colour, word) if level in (2, 3) else phrase.format(word)


def held_out_task(colour, level, seed):
    """The instruction at a phrasing level: 1 a held-out form with training verbs and nouns, 2 a training form
    with held-out verbs and nouns, 3 all held out, 4 as 3 with capitals and punctuation, 5 as 3 with a typo
    in the colour."""
    rng = np.random.default_rng(seed)
    held = {"verbs": A.HELD_OUT_VERBS, "nouns": A.HELD_OUT_NOUNS}
    # forms that use a verb and a noun
    with_both = tuple(f for f in A.FORMS if "{v}" in f and "{n}" in f)
    parts = {1: {"forms": A.HELD_OUT_FORMS}, 2: dict(held, forms=with_both)}
    parts = parts.get(level, dict(held, forms=A.HELD_OUT_FORMS))
    task = A.phrase(_typo(colour, rng) if level == 5 else colour, rng, **parts)
    if level == 4:                              # as typed: "Hey, could you find the RED marker for me?"
        shouted = " ".join(w.upper() if w == colour else w for w in task.split())
        task = "Hey, " + shouted + "?!."[int(rng.integers(3))]
    return task


def light(image, level):
    """Brightness, contrast and a colour cast: uint8 [H, W, 3] -> uint8 [H, W, 3]."""
    if level == 0:
        return image
    x = image.astype(np.float32)
    x = (x - x.mean()) * (1 - 0.1 * level) + x.mean() + 10 * level            # lower contrast, brighter
    x = x * np.array([1 + 0.05 * level, 1.0, 1 - 0.05 * level], np.float32)   # warm colour cast
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def background_colour(level):
    """Background RGB: from the training colour towards a warm grey."""
    t = level / 5
    return tuple(float(a * (1 - t) + b * t) for a, b in zip(R.BACKGROUND, (150, 120, 90)))


def background_texture(image, level):
    """From level 3, a checker texture on background pixels (those left at the background colour)."""
    if level < 3:
        return image
    bg = np.round(np.array(background_colour(level), np.float32)).astype(np.int16)
    is_bg = (np.abs(image.astype(np.int16) - bg).max(-1) <= 1)[..., None]
    yy, xx = np.mgrid[: image.shape[0], : image.shape[1]]
    checker = ((yy // 4 + xx // 4) % 2 * 2 - 1)[..., None] * 12 * (level - 2)
    return np.where(is_bg, np.clip(image.astype(np.int16) + checker, 0, 255), image).astype(np.uint8)


def sensor(image, level, seed):
    """Gaussian noise (std 4 * level), blur and JPEG compression, as a camera might add them."""
    if level == 0:
        return image
    noise = np.random.default_rng(seed).normal(0, 4 * level, image.shape)
    return A.degrade(image, noise, 0.2 * level, 95 - 15 * level)


class Perturbation:
    """One (type, level) for Reach2D(perturb=...): what the environment asks of it at each reset and frame."""

    def __init__(self, kind, level):
        if kind not in TYPES:
            raise ValueError(f"unknown perturbation {kind!r}; choose from {', '.join(TYPES)}")
        if level not in LEVELS:
            raise ValueError(f"perturbation level must be 0..5, got {level!r}")
        self.kind, self.level = kind, level

    def scene(self, seed):
        k, lv = self.kind, self.level
        if k == "layout" and lv:
            s = R.sample_scene(seed, n_targets=3 + (lv >= 2), min_sep=0.45 - 0.03 * lv)
        else:
            s = R.sample_scene(seed)
        if k == "robot_init":
            s = dict(s, start=push_start(s["start"], lv))
        if k == "language":
            s = dict(s, task=perturb_task(s["task"], s["colours"][s["goal"]], lv, seed))
        if k == "phrasing" and lv:
            s = dict(s, task=held_out_task(s["colours"][s["goal"]], lv, seed))
        return s

    def view(self):
        return camera_view(self.level) if self.kind == "camera" else None

    def background(self):
        return background_colour(self.level) if self.kind == "background" else R.BACKGROUND

    def image(self, image, seed):
        if self.kind == "light":
            return light(image, self.level)
        if self.kind == "background":
            return background_texture(image, self.level)
        if self.kind == "sensor":
            return sensor(image, self.level, seed)
        return image
