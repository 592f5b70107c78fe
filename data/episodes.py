"""An on-disk episode format, so the same model trains on anyone's demonstrations (numpy only).

One `.npz` file holds every frame of every episode, in episode order, with LeRobot-style keys:

    observation.image  uint8   [F, H, W, 3]   one camera; H == W, a multiple of 8, is the model's image_size
    observation.images.<name>                 or several cameras (LeRobot's keys), uint8 [F, H, W, 3] each, of
                                              any size: the model resizes them to --image_size (default 32)
    observation.state  float32 [F, D_s]       any D_s >= 1
    action             float32 [F, D_a]       any D_a >= 1; the action taken at that frame
    task               str     [F]            the instruction (constant within an episode)
    episode_index      int64   [F]            0, 0, ..., 1, 1, ...
    frame_index        int64   [F]            0, 1, 2, ... within each episode
    ground.goal        float32 [F, 2]         optional: where the image shows the named target (see below)
    ground.agent       float32 [F, 2]         optional: where the image shows the agent (the model then takes
                                              the offset to the goal from the image, not from the state)
    ground.xy          float32 [F, C, 2]      optional, with the next two: where each of C colours' target is
    ground.present     bool    [F, C]         whether that colour's target is in the scene
    ground.colours     str     [C]            the C colour words ("where is the <colour>?" queries)
    world              str     []             optional: "reach2d" lets train.py evaluate in closed loop
    camera             str     []             optional: the simulator's camera (Meta-World), which the
                                              checkpoint carries so evaluation renders the same view
    stats.<feature>.min / .max  float32 [D]   optional, for observation.state and action: the tokenizer's
                                              MinMax ranges (LeRobot's dataset stats), not the file's

A training sample is one frame and the chunk of the next H_p actions of its episode; the steps past the
episode's end are marked in `action_is_pad` (LeRobot's key): they carry no loss and are never read. Without
`ground.goal` the model trains without the grounding objective (goal_query=False). Positions in the ground.*
keys are image coordinates:
x from -1 (left edge) to 1 (right edge), y from -1 (bottom) to 1 (top); in the toy world these are also
the world's coordinates. Training-time augmentation of recorded frames (`augment_frac`) turns and zooms the
image about its centre (the fresh path's camera ranges, data/augment.py), shifts it by up to SHIFT_PX pixels
(the edge pixels repeat, as in DrQ), moving the ground.* positions with it, and adds sensor noise, blur and
JPEG (with several cameras: the sensor effects only, to each). The actions are not changed: a moved camera
does not move the robot. Without the turn and zoom, a model trained on 2000 toy episodes grounded the goal
> 0.15 off on 16% of new scenes (2.7% of its own) and reached 62% (docs/results.md).
"""
import os

import numpy as np

from data import augment as A
from data import reach2d as R
from tbd_grounding import repoint

REQUIRED = {"observation.state": np.float32, "action": np.float32, "episode_index": np.int64,
            "frame_index": np.int64}
STATS = ("observation.state", "action")
COLOUR_KEYS = ("ground.xy", "ground.present", "ground.colours")
SHIFT_PX = 2


def camera_keys(a):
    """The image keys of a file: ['observation.image'], or its 'observation.images.<name>' keys (sorted)."""
    many = sorted(k for k in a if k.startswith("observation.images."))
    if ("observation.image" in a) == bool(many):
        raise ValueError("an episode file holds either 'observation.image' (one camera) or "
                         "'observation.images.<name>' "
                         f"keys (several), not {'both' if many else 'neither'}")
    return many or ["observation.image"]


def file_dims(a):
    """What a model trained on the file must match: D_a, D_s, the camera names ((): the one at
    'observation.image')
    and, for that one square camera only, image_size (other images are resized at the model's input)."""
    cameras = tuple(k[len("observation.images."):] for k in camera_keys(a) if k != "observation.image")
    d = {"D_a": a["action"].shape[1], "D_s": a["observation.state"].shape[1], "cameras": cameras}
    return d if cameras else {**d, "image_size": a["observation.image"].shape[1]}


def has_stats(a):
    return any(k.startswith("stats.") for k in a)


def file_stats(a):
    """LeRobot-style {feature: {'min', 'max'}} from the file's stats.* keys, or None if it has none."""
    if not has_stats(a):
        return None
    return {f: {q: a[f"stats.{f}.{q}"] for q in ("min", "max")} for f in STATS}


def write_episodes(path, frames):
    """frames: dict of the keys above (arrays with one row per frame). Written without pickling."""
    arrays = {k: np.asarray(v) for k, v in frames.items()}
    arrays["task"] = np.asarray(frames["task"], dtype=str)
    check(arrays, path)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def load_episodes(path):
    """Read and check a file; returns the dict of arrays. Errors name the key (and the episode)."""
    if not os.path.exists(path):
        raise ValueError(f"no episode file at {path}")
    with open(path, "rb") as f:
        if f.read(2) != b"PK":                # every .npz is a zip archive
            raise ValueError(f"{path} is not a readable .npz episode file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError as e:                   # an array of Python objects: allow_pickle=False refuses it
        raise ValueError(f"{path}: holds pickled (object) arrays; store strings as numpy str arrays "
                         f"({e})") from None
    except Exception as e:                    # not a zip, or cut short
        raise ValueError(f"{path} is not a readable .npz episode file (not an .npz, or truncated): "
                         f"{type(e).__name__}: {e}") from None
    check(arrays, path)
    return arrays


def check(a, path="episodes"):
    for key, dtype in REQUIRED.items():
        if key not in a:
            raise ValueError(f"{path}: missing key {key!r} (required: {sorted(REQUIRED) + ['task']})")
        if a[key].dtype != dtype:
            raise ValueError(f"{path}: {key!r} must be {np.dtype(dtype).name}, got {a[key].dtype}")
    if len(a["action"]) == 0:
        raise ValueError(f"{path}: holds no frames (zero episodes); write at least one episode")
    if "task" not in a or a["task"].dtype.kind != "U":
        raise ValueError(f"{path}: missing key 'task' (one instruction string per frame)")
    F = len(a["action"])
    try:
        cams = camera_keys(a)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    for key in list(REQUIRED) + ["task"] + cams:
        if len(a[key]) != F:
            raise ValueError(f"{path}: {key!r} has {len(a[key])} rows but 'action' has {F}")
    for key in cams:
        img = a[key]
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[3] != 3:
            raise ValueError(f"{path}: {key!r} must be uint8 [F, H, W, 3], got {img.dtype} {list(img.shape)}")
    img = a[cams[0]]
    if cams == ["observation.image"] and (img.shape[1] != img.shape[2] or img.shape[1] % 8):
        raise ValueError(f"{path}: 'observation.image' must be [F, H, H, 3] with H a multiple of 8, got "
                         f"{list(img.shape)}")
    for f in STATS if has_stats(a) else ():
        for q in ("min", "max"):
            key, D = f"stats.{f}.{q}", a[f].shape[1] if a[f].ndim == 2 else -1
            ok = key in a and a[key].dtype == np.float32 and a[key].shape == (D,)
            if not ok or not np.isfinite(a[key]).all():
                raise ValueError(f"{path}: stats need finite float32 [{D}] arrays under every one of "
                                 f"{[f'stats.{g}.{r}' for g in STATS for r in ('min', 'max')]}; "
                                 f"{key!r} is not one")
    for key, name in (("observation.state", "D_s"), ("action", "D_a")):
        if a[key].ndim != 2 or a[key].shape[1] < 1:
            raise ValueError(f"{path}: {key!r} must be [F, {name}] with {name} >= 1, got "
                             f"{list(a[key].shape)}")
    for key in ("ground.goal", "ground.agent"):
        if key in a and (a[key].dtype != np.float32 or a[key].shape != (F, 2)):
            raise ValueError(f"{path}: {key!r} must be float32 [F, 2]")
    if "ground.agent" in a and "ground.goal" not in a:
        raise ValueError(f"{path}: 'ground.agent' is used with 'ground.goal' only")
    if any(k in a for k in COLOUR_KEYS):
        if not all(k in a for k in COLOUR_KEYS):
            raise ValueError(f"{path}: the colour labels need all of {COLOUR_KEYS}, got "
                             f"{[k for k in COLOUR_KEYS if k in a]}")
        C = len(a["ground.colours"])
        if a["ground.colours"].dtype.kind != "U" or a["ground.colours"].ndim != 1 or C < 1:
            raise ValueError(f"{path}: 'ground.colours' must be a list of C >= 1 words")
        if a["ground.xy"].dtype != np.float32 or a["ground.xy"].shape != (F, C, 2):
            raise ValueError(f"{path}: 'ground.xy' must be float32 [F={F}, C={C}, 2], got "
                             f"{a['ground.xy'].dtype} {list(a['ground.xy'].shape)}")
        if a["ground.present"].dtype != bool or a["ground.present"].shape != (F, C):
            raise ValueError(f"{path}: 'ground.present' must be bool [F={F}, C={C}]")
    ep, fr = a["episode_index"], a["frame_index"]
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        if not np.array_equal(rows, np.arange(rows[0], rows[0] + len(rows))):
            raise ValueError(f"{path}: episode {e}: its frames are not contiguous")
        if not np.array_equal(fr[rows], np.arange(len(rows))):
            raise ValueError(f"{path}: episode {e}: 'frame_index' must run 0, 1, 2, ...")
        labels = tuple(k for k in ("ground.goal", "ground.agent", "ground.xy") if k in a)
        for key in ("observation.state", "action") + labels:
            if not np.isfinite(a[key][rows]).all():
                raise ValueError(f"{path}: episode {e}: {key!r} contains NaN or inf")
        if len(set(a["task"][rows])) != 1:
            raise ValueError(f"{path}: episode {e}: 'task' changes within the episode")


class EpisodeDataset:
    """Random training samples from a loaded file: frames, and the chunk of the next `horizon` actions."""

    def __init__(self, arrays, horizon, augment_frac=0.0, filler_frac=0.0, repoint_frac=0.0, state_noise=0.0):
        self.a, self.horizon, self.augment_frac, self.filler_frac = arrays, horizon, augment_frac, filler_frac
        self.state_noise = state_noise      # Gaussian noise on the state, a share of each dimension's range
        self.repoint_frac = repoint_frac if all(k in arrays for k in COLOUR_KEYS + ("ground.goal",)) else 0.0
        _, first, inverse, counts = np.unique(arrays["episode_index"], return_index=True, return_inverse=True,
                                              return_counts=True)
        # each frame's episode's last frame (episodes are contiguous)
        self.last = (first + counts - 1)[inverse]
        self.dims = file_dims(arrays)                  # what a model trained on it must match
        self.cameras = self.dims["cameras"]            # (): the one camera at 'observation.image'
        self.camera_keys = camera_keys(arrays)          # the file's image keys, once
        st = arrays["observation.state"]
        self.state_span = st.max(0) - st.min(0)         # each state dimension's range

    def batch(self, rng, n):
        """The same dict as reach2d.training_batch, LeRobot's keys (ground.* only when the file has them)."""
        idx = rng.integers(0, len(self.a["action"]), size=n)
        steps = idx[:, None] + np.arange(self.horizon)[None]                     # [n, H_p]
        pad = steps > self.last[idx][:, None]                                    # past the episode's end
        steps = np.minimum(steps, self.last[idx][:, None])     # a filler from the same episode, never read
        out = {"observation.state": self.a["observation.state"][idx], "action": self.a["action"][steps],
               "action_is_pad": pad, "task": [str(t) for t in self.a["task"][idx]]}
        cams = self.camera_keys
        for key in cams + [k for k in ("ground.goal", "ground.agent", "ground.xy", "ground.present")
                           if k in self.a]:
            out[key] = self.a[key][idx]                 # indexing by an array copies: safe to change
        aug = rng.random(n) < self.augment_frac if self.augment_frac > 0 else np.zeros(n, bool)
        if aug.any() and self.cameras:                      # several cameras: sensor effects only, no shift
            for key in cams:                                # (which camera would ground.* follow?)
                out[key][aug] = A.random_sensor(out[key][aug], rng)
        elif aug.any():
            angle, _, zoom = A.random_views(rng, int(aug.sum()))         # the fresh path's rotation and zoom
            turned = turn_images(out["observation.image"][aug], angle, zoom)
            shifted, moved = shift_images(turned, rng, SHIFT_PX)
            out["observation.image"][aug] = A.random_sensor(shifted, rng)
            view = R.camera((angle, np.zeros((len(angle), 2)), zoom), len(angle))
            # the drawn positions move with the image
            for key in ("ground.goal", "ground.agent", "ground.xy"):
                if key in out:
                    at = moved.reshape((-1,) + (1,) * (out[key].ndim - 2) + (2,))
                    out[key][aug] = np.clip(view(out[key][aug]) + at, -1, 1)
        if self.repoint_frac > 0:
            repoint(out, [str(c) for c in self.a["ground.colours"]], rng, self.repoint_frac)
        if self.filler_frac > 0:
            out["task"] = A.rephrase(out["task"], [None] * n, rng, 0.0, self.filler_frac)
        if self.state_noise > 0:                    # the labels stay the expert's for the clean state
            noise = rng.normal(0, self.state_noise, out["observation.state"].shape) * self.state_span
            out["observation.state"] = (out["observation.state"] + noise).astype(np.float32)
        return out


def longest_task(a):
    """(word count, task) of the file's longest instruction, as the tokenizer counts words."""
    from tbd_vla import Tokenizer
    return max((len(Tokenizer.words_of(str(t))), str(t)) for t in np.unique(a["task"]))


def episode_bounds(dataset):
    """[(first, end)] frame ranges of a LeRobotDataset's episodes in its own indices, dataset[i]'s:
    v2's episode_data_index, or v3's meta.episodes, which lists every episode of the dataset with
    absolute bounds even when it was opened with episodes=[...] (then the chosen ones, in the
    order the dataset holds them, follow each other from 0)."""
    if getattr(dataset, "episode_data_index", None) is not None:
        starts, ends = dataset.episode_data_index["from"], dataset.episode_data_index["to"]
        return [(int(s), int(e)) for s, e in zip(starts, ends)]
    eps = dataset.meta.episodes
    columns = getattr(eps, "column_names", None) or list(eps)          # an HF Dataset, or a dict
    ids = [int(i) for i in eps["episode_index"]] if "episode_index" in columns else list(
        range(len(eps["dataset_from_index"])))
    length = {i: int(e) - int(s) for i, s, e in zip(ids, eps["dataset_from_index"], eps["dataset_to_index"])}
    chosen = getattr(dataset, "episodes", None)
    bounds = []
    at = 0
    for i in sorted(chosen) if chosen is not None else ids:
        bounds.append((at, at + length[int(i)], int(i)))
        at += length[int(i)]
    return bounds


def frame_image(x, key):
    """A LeRobot frame's image -> uint8 [H, W, 3]: uint8 as it is (channels first or last), float
    in [0, 1] scaled by 255."""
    x = x.numpy() if hasattr(x, "numpy") else np.asarray(x)
    if x.dtype == np.uint8:
        return x.transpose(1, 2, 0) if x.shape[0] == 3 and x.shape[-1] != 3 else x   # [3, H, W] -> [H, W, 3]
    if not np.issubdtype(x.dtype, np.floating) or x.min() < 0 or x.max() > 1:
        raise ValueError(f"from_lerobot: {key} must be uint8 or float in [0, 1], got {x.dtype} in "
                         f"[{x.min()}, {x.max()}]")
    return (x.transpose(1, 2, 0) * 255).round().astype(np.uint8)                     # [3, H, W] -> [H, W, 3]


def is_depth(feature):
    """A LeRobot feature that is a depth map: marked so in its video info, or with one channel."""
    info = feature.get("info") or {}
    return bool(info.get("video.is_depth_map")) or 3 not in tuple(feature.get("shape", (3,)))


def from_lerobot(dataset, path, log=print):
    """Write a LeRobotDataset (or an object with its surface: len, dataset[i], meta.camera_keys,
    meta.features, meta.stats, and episode bounds) to `path` in this format, one episode in memory at a
    time: each key streams into a .npy file on disk, and the .npz is zipped from those files. Depth cameras
    (one channel, or marked video.is_depth_map) are skipped, with a message."""
    import tempfile
    import zipfile
    if getattr(dataset, "delta_timestamps", None):
        raise ValueError("from_lerobot reads one frame per row: open the LeRobotDataset without "
                         f"delta_timestamps (it has {sorted(dataset.delta_timestamps)})")
    meta = dataset.meta
    cams = [k for k in meta.camera_keys if not is_depth(meta.features.get(k, {}))]
    for k in sorted(set(meta.camera_keys) - set(cams)):
        log(f"from_lerobot: skipping the depth camera {k!r} (this format takes RGB cameras only)")
    bounds = episode_bounds(dataset)
    F = bounds[-1][1] - bounds[0][0]
    with tempfile.TemporaryDirectory(dir=os.path.dirname(os.path.abspath(path))) as tmp:
        files, tasks = {}, []
        for e, (first, end, *source) in enumerate(bounds):
            frames = [dataset[i] for i in range(first, end)]                  # one episode in memory
            read = {int(f["episode_index"]) for f in frames if "episode_index" in f}
            if source and read - set(source):
                raise ValueError(f"from_lerobot: frames {first}-{end - 1} should be episode "
                                 f"{source[0]}, but hold episodes {sorted(read)}")
            cols = {k: np.stack([frame_image(f[k], k) for f in frames]) for k in cams}
            for k in ("observation.state", "action"):
                cols[k] = np.stack([np.asarray(f[k], np.float32) for f in frames])
            cols["episode_index"] = np.full(len(frames), e, np.int64)
            cols["frame_index"] = np.arange(len(frames), dtype=np.int64)
            tasks += [str(f["task"]) for f in frames]
            check({**cols, "task": np.asarray(tasks[-len(frames):])}, f"{path}, episode {e}")
            for k, v in cols.items():                        # append the episode to each key's .npy on disk
                if k not in files:
                    files[k] = np.lib.format.open_memmap(os.path.join(tmp, k + ".npy"), "w+", v.dtype,
                                                         (F,) + v.shape[1:])
                files[k][first - bounds[0][0]: end - bounds[0][0]] = v
        arrays = {"task": np.asarray(tasks)}
        for f in STATS:
            for q in ("min", "max"):
                if f in (meta.stats or {}) and q in meta.stats[f]:
                    arrays[f"stats.{f}.{q}"] = np.asarray(meta.stats[f][q], np.float32).reshape(-1)
        for k, v in arrays.items():
            np.save(os.path.join(tmp, k + ".npy"), v)
        for m in files.values():
            m.flush()
        with zipfile.ZipFile(path + ".tmp", "w", zipfile.ZIP_DEFLATED) as z:
            for k in list(files) + list(arrays):
                z.write(os.path.join(tmp, k + ".npy"), k + ".npy")
    os.replace(path + ".tmp", path)
    log(f"from_lerobot: wrote {path}: {F} frames, {len(bounds)} episodes, cameras {cams}")
    return path


def to_lerobot(npz_path, root, repo_id=None, fps=10, log=print):
    """Write a .npz of episodes as a local LeRobotDataset at `root` (repo_id "local/<file name>",
    images stored as images, not video). The ground.* labels become observation.ground.* features,
    since LeRobot's processors pass only observation keys on to a policy: goal and agent [2], the
    colours' xy flattened [2C] (their words its "names") and present as 0/1 [C]."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    a = load_episodes(npz_path)
    repo_id = repo_id or "local/" + os.path.splitext(os.path.basename(npz_path))[0]
    cams = camera_keys(a)
    features = {k: {"dtype": "image", "shape": a[k].shape[1:], "names": ["height", "width", "channel"]}
                for k in cams}
    for k in ("observation.state", "action"):
        features[k] = {"dtype": "float32", "shape": a[k].shape[1:], "names": None}
    colours = [str(c) for c in a.get("ground.colours", [])]
    for k in ("ground.goal", "ground.agent", "ground.xy", "ground.present"):
        if k in a:
            shape = (int(np.prod(a[k].shape[1:])),)
            names = {"colours": colours} if k == "ground.xy" else None
            features["observation." + k] = {"dtype": "float32", "shape": shape, "names": names}
    ds = LeRobotDataset.create(repo_id, fps, features, root=root, use_videos=False)
    for e in np.unique(a["episode_index"]):
        for i in np.flatnonzero(a["episode_index"] == e):
            frame = {k: a[k][i] for k in features if not k.startswith("observation.ground.")}
            for k in features.keys() - frame.keys():                     # the labels, flat float32
                frame[k] = a[k.removeprefix("observation.")][i].reshape(-1).astype(np.float32)
            ds.add_frame({**frame, "task": str(a["task"][i])})
        ds.save_episode()
    ds.finalize()
    log(f"to_lerobot: wrote {root} ({repo_id}): {len(a['action'])} frames, "
        f"{len(np.unique(a['episode_index']))} episodes, features {sorted(features)}")
    return ds


def turn_images(images, angle, zoom):
    """Images [n, H, W, 3] seen through a camera turned by angle [n] and zoomed by zoom [n] about the centre
    (reach2d.camera's map without a shift): bilinear resampling, the edge pixels repeat."""
    n, H, W = images.shape[:3]
    gx, gy = np.meshgrid((np.arange(W) + 0.5) / W * 2 - 1, 1 - (np.arange(H) + 0.5) / H * 2)   # pixel centres
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    # where each pixel looks: the inverse map
    x = (c * gx + s * gy) / zoom[:, None, None]
    y = (-s * gx + c * gy) / zoom[:, None, None]
    col = np.clip((x + 1) / 2 * W - 0.5, 0, W - 1)
    row = np.clip((1 - y) / 2 * H - 0.5, 0, H - 1)
    c0, r0 = np.minimum(col.astype(int), W - 2), np.minimum(row.astype(int), H - 2)
    fc, fr = (col - c0)[..., None], (row - r0)[..., None]
    i = np.arange(n)[:, None, None]
    im = images.astype(np.float32)
    top = im[i, r0, c0] * (1 - fc) + im[i, r0, c0 + 1] * fc
    bottom = im[i, r0 + 1, c0] * (1 - fc) + im[i, r0 + 1, c0 + 1] * fc
    return np.round(top * (1 - fr) + bottom * fr).astype(np.uint8)


def shift_images(images, rng, k):
    """Each image [n, H, W, 3] moved by up to k pixels along each axis; the edge pixels repeat (DrQ).
    -> (images, how far the content moved [n, 2] in image coordinates: x right, y up, 2 / H per pixel)."""
    H, W = images.shape[1:3]
    pad = np.pad(images, ((0, 0), (k, k), (k, k), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * k + 1, (2, len(images)))
    out = np.stack([p[y: y + H, x: x + W] for p, y, x in zip(pad, dy, dx)])
    # a crop further right moves it left
    return out, np.stack([(k - dx) * 2 / W, (dy - k) * 2 / H], -1).astype(np.float32)


def build_reach2d(path, episodes=400, noise_frac=0.6, noise_std=0.02, seed=0, colour_labels=True):
    """The toy world's demonstrations in this format: expert rollouts from training seeds
    (colour_labels=False:
    without the optional ground.agent, ground.xy, ground.present and ground.colours, as the file was
    before)."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observation.image", "observation.state", "action", "task", "episode_index",
                            "frame_index", "ground.goal", "ground.agent", "ground.xy", "ground.present")}
    for e in range(episodes):
        env = R.Reach2D()
        obs = env.reset(int(rng.integers(R.TRAIN_SEED_MIN, 2**31 - 1)))
        noisy = rng.random() < noise_frac
        for t in range(R.MAX_STEPS):
            a = env.expert()                                        # the label: the clean expert's action
            xy, present = R.grounding_labels(env.scene["targets"][None], [env.scene["colours"]])
            for k, v in (("observation.image", obs["observation.image"]),
                         ("observation.state", obs["observation.state"]),
                         ("action", a.astype(np.float32)), ("task", obs["task"]), ("episode_index", e),
                         ("frame_index", t), ("ground.goal", env.goal.astype(np.float32)),
                         ("ground.agent", env.pos.astype(np.float32)), ("ground.xy", xy[0]),
                         ("ground.present", present[0])):
                cols[k].append(v)
            obs, _, term, trunc, _ = env.step(a + noisy * rng.normal(0, noise_std, 2))
            if term or trunc:
                break
    frames = {k: np.stack(v) if k != "task" else v for k, v in cols.items()}
    frames["episode_index"] = frames["episode_index"].astype(np.int64)
    frames["frame_index"] = frames["frame_index"].astype(np.int64)
    frames["world"] = np.asarray("reach2d")
    frames["ground.colours"] = np.asarray(R.COLOUR_NAMES)
    if not colour_labels:                                           # the file as it was before these keys
        frames = {k: v for k, v in frames.items() if k not in COLOUR_KEYS + ("ground.agent",)}
    write_episodes(path, frames)
    return path
