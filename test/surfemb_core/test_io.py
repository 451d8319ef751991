"""Durable writes (surfemb_core.io): old-or-new under SIGKILL, no temp file after an error,
strict JSON, one PNG writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from surfemb_core.errors import ShapeError
from surfemb_core.io import (
    append_durable,
    atomic_open,
    atomic_write_bytes,
    dumps_json,
    json_safe,
    save_png,
    write_json,
)

ROOT = Path(__file__).resolve().parents[2]

# A writer that goes through atomic_open in 1 MiB chunks, announces the first chunk, then keeps
# writing slowly, so the parent can SIGKILL it in the middle of the write.
_SLOW_WRITER = r"""
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from surfemb_core.io import atomic_open
target, started = Path(sys.argv[2]), Path(sys.argv[3])
with atomic_open(target, "wb") as f:
    for i in range(64):
        f.write(bytes([66]) * (1 << 20))
        f.flush()
        if i == 0:
            started.write_text("1")
        time.sleep(0.05)
"""

# A writer that writes one large payload with atomic_write_bytes (killed at a random moment).
_BIG_WRITER = r"""
import sys
sys.path.insert(0, sys.argv[1])
from surfemb_core.io import atomic_write_bytes
print("go", flush=True)
atomic_write_bytes(sys.argv[2], bytes([66]) * (48 << 20))
"""


def _hidden_temps(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


def test_sigkill_during_a_large_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "big.bin"
    old = b"old content\n" * 1000
    target.write_bytes(old)
    started = tmp_path / "started"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(ROOT), str(target),
                             str(started)])
    try:
        deadline = time.monotonic() + 60
        while not started.exists():
            assert proc.poll() is None, "writer exited before writing"
            assert time.monotonic() < deadline, "writer did not start"
            time.sleep(0.01)
        temps = _hidden_temps(tmp_path)
        assert len(temps) == 1 and temps[0].stat().st_size >= 1 << 20  # mid-write for sure
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert target.read_bytes() == old                  # the reader sees the old file, whole


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.2, 0.5])
def test_sigkill_at_any_moment_gives_old_or_new(tmp_path, delay_s):
    target = tmp_path / "big.bin"
    old = b"A" * 1000
    target.write_bytes(old)
    proc = subprocess.Popen([sys.executable, "-c", _BIG_WRITER, str(ROOT), str(target)],
                            stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(delay_s)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
        proc.stdout.close()
    data = target.read_bytes()
    assert data == old or (len(data) == 48 << 20 and data.count(b"B") == len(data))


def test_an_error_inside_the_write_keeps_the_old_file_and_no_temp(tmp_path):
    target = tmp_path / "x.json"
    target.write_text('{"a": 1}\n')
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(target, "w") as f:
            f.write('{"a": 2')
            raise RuntimeError("boom")
    assert target.read_text() == '{"a": 1}\n'
    assert _hidden_temps(tmp_path) == []
    # a value that is not JSON fails before anything is opened
    with pytest.raises(TypeError):
        write_json(target, {"a": object()})
    assert target.read_text() == '{"a": 1}\n' and _hidden_temps(tmp_path) == []
    atomic_write_bytes(tmp_path / "new" / "sub" / "y.bin", b"xy")     # folders are created
    assert (tmp_path / "new" / "sub" / "y.bin").read_bytes() == b"xy"


def test_the_new_file_is_fsynced_and_the_folder_too(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def spy(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    atomic_write_bytes(tmp_path / "f.bin", b"1")
    assert len(synced) == 2
    assert Path(synced[0]).parent == tmp_path and Path(synced[0]).name.endswith(".tmp")
    assert Path(synced[1]) == tmp_path


def test_json_is_strict_never_nan(tmp_path):
    obj = {"val_loss": float("nan"), "inf": np.float32("inf"), "n": np.int64(3),
           "a": np.arange(2), "t": (1.5, None), "p": tmp_path, 4: True}
    text = dumps_json(obj)
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"val_loss": None, "inf": None, "n": 3, "a": [0, 1],
                                "t": [1.5, None], "p": str(tmp_path), "4": True}
    assert json_safe(float("-inf")) is None
    p = write_json(tmp_path / "s.json", {"x": float("nan")})
    assert json.loads(p.read_text()) == {"x": None}


def test_append_durable(tmp_path):
    p = tmp_path / "log.txt"
    append_durable(p, "a\n")
    append_durable(p, "b\n")
    assert p.read_text() == "a\nb\n"


def test_save_png_round_trip_and_errors(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    p = save_png(tmp_path / "a" / "x.png", rgb)
    assert np.array_equal(cv2.imread(str(p))[..., ::-1], rgb)
    grey16 = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    assert np.array_equal(cv2.imread(str(save_png(tmp_path / "g.png", grey16)),
                                     cv2.IMREAD_UNCHANGED), grey16)
    with pytest.raises(ShapeError, match="uint8"):
        save_png(tmp_path / "f.png", rgb.astype(np.float32))
    with pytest.raises(ShapeError, match=".png"):
        save_png(tmp_path / "f.jpg", rgb)
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError):
        save_png(tmp_path / "file" / "x.png", rgb)   # the parent is a file
    # the viz and eval modules use this one writer
    from surfemb_core.eval import plots
    from surfemb_core.viz import embeddings

    assert plots.save_png is save_png and embeddings.save_png is save_png
