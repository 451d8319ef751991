"""``torchrun`` with two CPU processes (gloo on loopback): both ranks end with equal weights."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from train_bop_fixture import shared_toy_bop

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_cpu_processes_end_with_identical_weights(tmp_path, tmp_path_factory):
    root = shared_toy_bop(tmp_path_factory)  # 2 scenes x 2 images, shared with other tests
    out = tmp_path / "run"
    env = dict(os.environ, GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1",
               MASTER_ADDR="127.0.0.1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()),
           "-m", "surfemb_core.cli.train", "--data", str(root), "--out", str(out),
           "--steps", "2", "--batch", "4", "--workers", "1", "--threads", "1", "--res", "64",
           "--n-pos", "32", "--n-neg", "32", "--width", "0.25", "--min-px-visib", "200",
           "--val-fraction", "0", "--warmup", "0", "--ckpt-every", "2", "--device", "cpu",
           "--no-progress", "--write-weights-hash"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    h0 = (out / "weights_hash.rank0.txt").read_text().strip()
    h1 = (out / "weights_hash.rank1.txt").read_text().strip()
    assert len(h0) == 64 and h0 == h1
    assert json.loads((out / "latest.json").read_text())["step"] == 2

    from surfemb_core.models.checkpoint import load_checkpoint
    from surfemb_core.train.trainer import state_dict_sha256

    loaded = load_checkpoint(out / "model.pt")
    assert loaded.spec["training"]["world_size"] == 2
    assert state_dict_sha256(loaded.model) == h0


@pytest.mark.slow
def test_a_two_process_run_resumes_in_one_process(tmp_path):
    # Resume from any rank count: weights, optimizer and step carry over (the data stream is
    # re-sharded, so the batches differ from an uninterrupted two-process run).
    root = tmp_path / "bop"
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import train_bop_fixture as f; "
            "f.write_toy_bop(sys.argv[2], n_scenes=1, n_images=2, size=128)")
    subprocess.run([sys.executable, "-c", code, str(HERE), str(root)], check=True)
    out = tmp_path / "run"
    common = ["--data", str(root), "--out", str(out), "--batch", "4", "--workers", "0",
              "--threads", "1", "--res", "64", "--n-pos", "32", "--n-neg", "32", "--width",
              "0.25", "--min-px-visib", "200", "--val-fraction", "0", "--warmup", "0",
              "--ckpt-every", "2", "--device", "cpu", "--no-progress", "--share-negatives"]
    env = dict(os.environ, GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1",
               MASTER_ADDR="127.0.0.1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--rdzv-backend", "c10d",
           "--rdzv-endpoint", f"127.0.0.1:{_free_port()}",
           "-m", "surfemb_core.cli.train", *common, "--steps", "2"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    from surfemb_core.models.checkpoint import load_checkpoint

    two = load_checkpoint(out / "checkpoints" / "step_00000002.pt")
    assert two.extra["trainer"]["world_size"] == 2
    proc = subprocess.run([sys.executable, "-m", "surfemb_core.cli.train", *common, "--steps",
                           "4", "--resume"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "re-sharded" in proc.stderr
    one = load_checkpoint(out / "model.pt")
    assert one.step == 4 and one.spec["training"]["world_size"] == 1
