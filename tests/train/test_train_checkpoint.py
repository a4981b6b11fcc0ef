"""Checkpoints are complete and verified, or refused: truncation, interrupted saves, pruning, RNG."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

import occtens.train.checkpoint as ck
from occtens.pretrained import CheckpointError
from occtens.train.checkpoint import (
    capture_rng_state,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)


def _state(v: float) -> dict:
    return {"model": {"w": torch.full((3, 2), v)}, "note": "x", "epoch": 1}


def test_round_trip_and_latest(tmp_path):
    root = tmp_path / "checkpoints"
    assert latest_checkpoint(root) is None
    p1 = save_checkpoint(root, 1, _state(1.0))
    p2 = save_checkpoint(root, 2, _state(2.0))
    assert latest_checkpoint(root) == p2 and p1.name == "step_00000001"
    got = load_checkpoint(latest_checkpoint(root))
    assert got["step"] == 2 and torch.equal(got["model"]["w"], torch.full((3, 2), 2.0)) and got["epoch"] == 1


def test_truncated_state_is_refused(tmp_path):
    p = save_checkpoint(tmp_path, 5, _state(1.0))
    blob = (p / "state.pt").read_bytes()
    (p / "state.pt").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match=r"state\.pt: \d+ bytes but the manifest records \d+: truncated"):
        load_checkpoint(p)


def test_same_size_corruption_is_refused(tmp_path):
    p = save_checkpoint(tmp_path, 5, _state(1.0))
    blob = bytearray((p / "state.pt").read_bytes())
    blob[-20] ^= 0xFF
    (p / "state.pt").write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="SHA-256 differs"):
        load_checkpoint(p)


def test_folder_without_manifest_is_incomplete(tmp_path):
    p = save_checkpoint(tmp_path, 3, _state(1.0))
    (p / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete checkpoint"):
        load_checkpoint(p)


def test_crash_mid_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    root = tmp_path / "checkpoints"
    save_checkpoint(root, 1, _state(1.0))
    real = ck._write_fsync

    def crash_on_manifest(path, data):
        if path.name == "manifest.json":
            real(path, data[: len(data) // 3])  # a half-written manifest, then the process "dies"
            raise KeyboardInterrupt("killed mid-save")
        real(path, data)

    monkeypatch.setattr(ck, "_write_fsync", crash_on_manifest)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(root, 2, _state(2.0))
    monkeypatch.setattr(ck, "_write_fsync", real)
    # latest still names step 1 and it loads with step 1's weights; step 2 never became visible
    assert latest_checkpoint(root).name == "step_00000001"
    assert torch.equal(load_checkpoint(latest_checkpoint(root))["model"]["w"], torch.full((3, 2), 1.0))
    assert [s for s, _ in list_checkpoints(root)] == [1]
    assert not (root / "step_00000002").exists()


def test_crash_before_rename_leftover_is_ignored_and_cleaned(tmp_path):
    root = tmp_path / "checkpoints"
    save_checkpoint(root, 1, _state(1.0))
    junk = root / ".step_00000002.tmp-123-456"
    junk.mkdir()
    (junk / "state.pt").write_bytes(b"partial")
    assert latest_checkpoint(root).name == "step_00000001"
    save_checkpoint(root, 3, _state(3.0))
    assert not junk.exists()


def test_keep_prunes_oldest(tmp_path):
    for s in range(1, 5):
        save_checkpoint(tmp_path, s, _state(float(s)), keep=2)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [3, 4]


def test_latest_naming_a_missing_folder_is_refused(tmp_path):
    save_checkpoint(tmp_path, 1, _state(1.0))
    (tmp_path / "latest").write_text("step_00000009\n")
    with pytest.raises(CheckpointError, match="step_00000009, which does not exist"):
        latest_checkpoint(tmp_path)


def test_manifest_step_must_match_content(tmp_path):
    p = save_checkpoint(tmp_path, 4, _state(1.0))
    m = json.loads((p / "manifest.json").read_text())
    q = save_checkpoint(tmp_path / "other", 7, _state(1.0))
    # swap in another checkpoint's state with a matching checksum but a different step
    (p / "state.pt").write_bytes((q / "state.pt").read_bytes())
    m["files"]["state.pt"] = json.loads((q / "manifest.json").read_text())["files"]["state.pt"]
    (p / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CheckpointError, match="does not match its manifest"):
        load_checkpoint(p)


def test_rng_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    np.random.randn()  # leave a cached gaussian behind (part of numpy's state)
    state = capture_rng_state()
    want = (random.random(), np.random.randn(3), torch.rand(3))
    p = save_checkpoint(tmp_path, 1, {"rng": state})
    random.seed(99)
    np.random.seed(99)
    torch.manual_seed(99)
    restore_rng_state(load_checkpoint(p)["rng"])  # weights_only load of the converted state
    got = (random.random(), np.random.randn(3), torch.rand(3))
    assert got[0] == want[0] and np.array_equal(got[1], want[1]) and torch.equal(got[2], want[2])


def test_state_manifest_and_folders_are_synced_before_latest_moves(tmp_path, monkeypatch):
    """A crash right after ``latest`` moves must find the files it names on disk: every fsync of the
    new checkpoint (state, manifest, its folder, the parent's rename) comes before that replace."""
    import os

    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    root = tmp_path / "checkpoints"
    save_checkpoint(root, 1, _state(1.0))
    events.clear()
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save_checkpoint(root, 2, _state(2.0))
    moved = events.index(("replace", str(root / "latest")))
    before = [p for kind, p in events[:moved] if kind == "fsync"]
    tmp_dir = [p for p in before if os.path.basename(p).startswith(".step_00000002.tmp-")]
    assert any(p.endswith("/state.pt") and ".step_00000002.tmp-" in p for p in before), events
    assert any(p.endswith("/manifest.json") and ".step_00000002.tmp-" in p for p in before), events
    assert tmp_dir, f"the new checkpoint's folder was not synced: {events}"
    assert str(root) in before[before.index(tmp_dir[0]) + 1:], f"the rename in {root} was not synced: {events}"
