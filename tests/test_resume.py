"""Resuming: a run killed with SIGKILL resumes from its last checkpoint and ends with the same weights as a
run that was never interrupted (CPU, fixed seed, one thread)."""
import os
import signal
import subprocess
import sys
import time

import torch

from conftest import ROOT, ROOT_ENV

ARGS = ["--d_model=32", "--n_layer=1", "--batch_size=4", "--stats_samples=64", "--eval_episodes=0",
        "--log_interval=10", "--ckpt_interval=1", "--max_iters=120"]


def train(out, *extra, timeout=300):
    r = subprocess.run([sys.executable, "train.py", f"--out_dir={out}", *ARGS, *extra], cwd=ROOT,
                       env=ROOT_ENV,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def weights(out):
    return torch.load(os.path.join(out, "ckpt.pt"), weights_only=True)


def test_a_killed_run_resumes_to_the_weights_of_an_uninterrupted_run(tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    train(ref)
    p = subprocess.Popen([sys.executable, "train.py", f"--out_dir={cut}", *ARGS], cwd=ROOT, env=ROOT_ENV,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (cut / "ckpt.pt").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.01)
    time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    # the last checkpoint is whole, even after a kill
    killed_at = weights(cut)["iter_num"]
    assert 1 <= killed_at < 120, killed_at
    out = train(cut, "--init_from=resume")
    assert f"resumed from {cut / 'ckpt.pt'} at iter {killed_at}" in out
    assert_same_training_state(weights(ref), weights(cut), 120)


def assert_same_training_state(a, b, iters):
    """Bit for bit (one thread on a CPU): the weights and every optimizer moment and step count."""
    assert a["iter_num"] == b["iter_num"] == iters
    assert a["model"].keys() == b["model"].keys()
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys() and a["optimizer"]["param_groups"] == b["optimizer"]["param_groups"]
    for p in sa:
        assert sa[p].keys() == sb[p].keys()
        for k in sa[p]:
            assert torch.equal(torch.as_tensor(sa[p][k]), torch.as_tensor(sb[p][k])), (p, k)


def losses(log):
    """{step: the loss part of its log line}; timings differ from run to run, losses must not."""
    return {int(l.split()[1].split("/")[0]): l.split("|")[1] for l in log.splitlines()
            if l.startswith("step")}


def test_resume_restores_step_schedule_and_rng(tmp_path):
    """Steps 6-8 after a resume at step 5 log exactly the losses of an uninterrupted 8-step run: the same
    data (numpy RNG), the same masks (torch RNG) and the same learning rates."""
    ref = losses(train(tmp_path / "ref", "--max_iters=8", "--log_interval=1"))
    # warmup: the lr does not depend on max_iters
    train(tmp_path / "cut", "--max_iters=5")
    ck = weights(tmp_path / "cut")
    assert ck["iter_num"] == 5 and ck["world_size"] == 1 and len(ck["numpy_rng"]) == len(ck["torch_rng"]) == 1
    assert ck["cuda_rng"] == []                                    # CPU: nothing to restore on a device
    out = losses(train(tmp_path / "cut", "--init_from=resume", "--max_iters=8", "--log_interval=1"))
    assert sorted(out) == [6, 7, 8]                                # continues at step 6, not from 1
    assert all(out[s] == ref[s] for s in (6, 7, 8)), (out, ref)
    assert_same_training_state(weights(tmp_path / "ref"), weights(tmp_path / "cut"), 8)


def test_resume_without_a_checkpoint_says_so(tmp_path):
    r = subprocess.run([sys.executable, "train.py", f"--out_dir={tmp_path}", "--init_from=resume"], cwd=ROOT,
                       env=ROOT_ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "ckpt.pt" in r.stderr


def test_resuming_on_a_file_recorded_through_another_camera_is_refused(tmp_path):
    from data.episodes import build_reach2d, load_episodes, write_episodes
    a = load_episodes(build_reach2d(str(tmp_path / "toy.npz"), episodes=2))
    for view in ("corner", "topview"):                  # the same frames, said to come from two cameras
        write_episodes(str(tmp_path / f"{view}.npz"), {**a, "camera": view})
    train(tmp_path / "out", f"--dataset={tmp_path / 'corner.npz'}", "--max_iters=2")
    assert torch.load(tmp_path / "out" / "ckpt.pt", weights_only=True)["camera"] == "corner"
    r = subprocess.run([sys.executable, "train.py", f"--out_dir={tmp_path / 'out'}", *ARGS, "--max_iters=4",
                        "--init_from=resume", f"--dataset={tmp_path / 'topview.npz'}"], cwd=ROOT,
                       env=ROOT_ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "camera 'topview'" in r.stderr and "'corner'" in r.stderr
