"""Training-time augmentation: the camera, the background, the sensor and the instruction (numpy + pillow).

An augmented training sample is rendered through a random camera (rotation, zoom and shift), on a random
background colour, then gets sensor noise, blur and JPEG at random strengths. The action labels are in
world coordinates, so none of this changes them. The grounding answers are what the image shows: where
the targets and the agent are drawn, so they move with the camera; the offset from the agent to the goal
that the model computes from them is not changed by a shift, only turned and scaled by the rotation and
the zoom. The ranges are "small": the evaluation suite's level 3 (data/perturb.py) lies at the edge of
each, levels 4 and 5 outside.

The instruction is re-drawn from a larger set of phrasings than the scene's four, and sometimes gets a
made-up word, so that words the model has not seen (hashed to shared tokens) are words it learned to skip.
"""
import io

import numpy as np

ANGLE = np.deg2rad(12.0)       # camera rotation: U(-ANGLE, ANGLE)
SHIFT = 0.1                    # camera shift per axis, arena units: U(-SHIFT, SHIFT)
ZOOM = 0.12                    # camera zoom: U(1 - ZOOM, 1 + ZOOM)
BACKGROUND_MIX = 0.6           # background: up to this far from the training colour towards a random one
# sensor: noise std U(0, NOISE), blur U(0, BLUR), JPEG quality U(*JPEG)
NOISE, BLUR, JPEG = 12.0, 0.6, (50, 95)

# instructions: "{v}" a verb phrase, "{c}" the colour, "{n}" a noun (reach2d.PHRASES are among them)
VERBS = ("reach", "go to", "move to", "touch", "head to", "get to", "drive to", "steer to", "navigate to",
         "go over to")
NOUNS = ("target", "one", "dot", "disc", "circle", "spot")
FORMS = ("{v} the {c} {n}", "{v} the {n} that is {c}", "please {v} the {c} {n}", "{v} the {c} {n} please",
         "the {c} {n}", "can you {v} the {c} {n}", "now {v} the {c} {n}", "{c}", "{v} {c}")
# held out from training, for the evaluation suite's "phrasing" rows (perturb.py)
HELD_OUT_VERBS = ("approach", "make your way to", "find", "stop at", "park on")
HELD_OUT_NOUNS = ("marker", "ball", "blob", "mark")
HELD_OUT_FORMS = ("i want you to {v} the {c} {n}", "{v} that {c} {n} over there",
                  "could you {v} the {c} {n} for me",
                  "your goal is to {v} the {c} {n}", "{v} the {n} coloured {c}")
# the training words
WORDS = tuple(sorted({w for p in VERBS + NOUNS + FORMS for w in p.split() if "{" not in w}))


def random_views(rng, n):
    """(angle [n], shift [n, 2], zoom [n]) for reach2d.render(view=...)."""
    return (rng.uniform(-ANGLE, ANGLE, n), rng.uniform(-SHIFT, SHIFT, (n, 2)),
            rng.uniform(1 - ZOOM, 1 + ZOOM, n))


def random_backgrounds(rng, n, base):
    """RGB [n, 3]: the training colour `base` moved up to BACKGROUND_MIX of the way to a random dark
    colour."""
    return base + rng.uniform(0, BACKGROUND_MIX, (n, 1)) * (rng.uniform(0, 160, (n, 3)) - np.asarray(base))


def degrade(image, noise, blur, quality):
    """What a camera adds: uint8 image [H, W, 3] + noise [H, W, 3], a Gaussian blur of radius `blur`, then
    JPEG
    at `quality` -> uint8 [H, W, 3]. Shared by the training augmentation and the evaluation's sensor level."""
    from PIL import Image, ImageFilter
    pil = Image.fromarray(np.clip(np.round(image.astype(np.float32) + noise), 0, 255).astype(np.uint8))
    pil = pil.filter(ImageFilter.GaussianBlur(radius=blur))
    buf = io.BytesIO()
    pil.save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), dtype=np.uint8).copy()


def random_sensor(images, rng):
    """Noise, blur and JPEG at random strengths, image by image: uint8 [n, H, W, 3] -> the same."""
    out = np.empty_like(images)
    for i, im in enumerate(images):
        noise = rng.normal(0, rng.uniform(0, NOISE), im.shape)
        out[i] = degrade(im, noise, rng.uniform(0, BLUR), int(rng.integers(JPEG[0], JPEG[1] + 1)))
    return out


def phrase(colour, rng, forms=FORMS, verbs=VERBS, nouns=NOUNS):
    """One instruction naming `colour`, drawn from the forms, verbs and nouns given."""
    pick = lambda xs: xs[int(rng.integers(len(xs)))]
    return pick(forms).format(v=pick(verbs), c=colour, n=pick(nouns))


def made_up_word(rng):
    """A random word of 5-8 letters: almost surely in no vocabulary and not one typo from a word in it, so it
    hashes to a shared token."""
    return "".join(chr(97 + i) for i in rng.integers(0, 26, int(rng.integers(5, 9))))


def rephrase(tasks, colours, rng, rephrase_frac, filler_frac):
    """The instructions of a batch, a share rephrase_frac re-drawn by phrase() and a share filler_frac with
    one
    made-up word inserted at a random place."""
    out = []
    for task, colour in zip(tasks, colours):
        words = (phrase(colour, rng) if rng.random() < rephrase_frac else task).split()
        if rng.random() < filler_frac:
            words.insert(int(rng.integers(len(words) + 1)), made_up_word(rng))
        out.append(" ".join(words))
    return out
