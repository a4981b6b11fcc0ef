"""Runs know their inputs and one trainer holds a run folder.

- ``--resume`` on other data is refused with the run's and ``--data``'s checksums, before anything
  in the run folder changes; ``--retokenize`` (world) / ``--allow-new-data`` (tokenizer) continue
  on the new data and say so; the same data resumes as before.
- A token cache records the data it was made from and is never reused for other data.
- A second trainer on a locked run folder is refused naming the holder's PID; the lock dies with
  the holder, ``kill -9`` included.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_tiny_data import make_tiny_index  # noqa: E402

from occtens.cli import main  # noqa: E402
from occtens.data.fingerprint import index_sha256, input_checksums, split_sha256  # noqa: E402
from occtens.data.index import SceneIndex  # noqa: E402
from occtens.io import atomic_save_npz  # noqa: E402
from occtens.presets import tiny  # noqa: E402
from occtens.tokenizer.cache import StaleTokenCacheError, load_token_cache  # noqa: E402
from occtens.tokenizer.scene import load_tokenizer  # noqa: E402
from occtens.train.lock import LOCK_FILE, RunLock, RunLockedError, hold_run_lock  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
QUIET = ["--no-progress", "--no-tensorboard"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two different tiny datasets (A: 2 train scenes, B: 3) and a 2-step tokenizer run on A."""
    root = tmp_path_factory.mktemp("guard")
    grid = tiny().tokenizer.grid_spec()
    a = make_tiny_index(root / "a", grid, train_scenes=2, val_scenes=1, frames=6)
    b = make_tiny_index(root / "b", grid, train_scenes=3, val_scenes=1, frames=6)
    tok = root / "tok"
    assert main(["train", "tokenizer", "--preset", "tiny", "--data", str(a), "--out", str(tok), "--max-steps", "2",
                 *QUIET]) == 0
    return a, b, tok


def _sums(index_path: Path) -> dict:
    return input_checksums(SceneIndex.load(index_path), ["train", "val"])


def _tree_sha(folder: Path) -> str:
    """Every file's path and bytes under ``folder``: equal before and after means nothing was written."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def _world(data, out: Path, index: Path, steps: int, *extra: str) -> list[str]:
    _, _, tok = data
    return ["train", "world", "--data", str(index), "--tokenizer", str(tok), "--out", str(out), "--max-steps",
            str(steps), *QUIET, *extra]


def _step(run: Path) -> int:
    return int((run / "checkpoints" / "latest").read_text().strip().split("_")[1])


# ---------------------------------------------------------------------- checksums


def test_checksums_follow_the_data_not_the_json_layout(tmp_path):
    """Re-saving the index keeps both checksums; rewriting one label file (same path) changes the
    data checksum of its split only; a changed pose changes the data checksum too."""
    grid = tiny().tokenizer.grid_spec()
    path = make_tiny_index(tmp_path / "d", grid, train_scenes=1, val_scenes=1, frames=3)
    idx = SceneIndex.load(path)
    base = (index_sha256(idx), split_sha256(idx, "train"), split_sha256(idx, "val"))
    path.write_text(json.dumps(json.loads(path.read_text()), indent=4))  # another layout, same content
    again = SceneIndex.load(path)
    assert (index_sha256(again), split_sha256(again, "train"), split_sha256(again, "val")) == base
    label = again.label_file(again.scene("scene-0000").frames[1])  # scene-0000 is the train split
    st = os.stat(label)
    sem = np.load(label)["semantics"]
    sem[0, 0, 0] = 4
    atomic_save_npz(label, semantics=sem, mask_lidar=np.ones_like(sem), mask_camera=np.ones_like(sem))
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert split_sha256(again, "train") != base[1]
    assert split_sha256(again, "val") == base[2]
    assert index_sha256(again) == base[0]  # the index itself did not change
    again.scenes[1].frames[0].ego2global[0, 3] += 0.5  # a pose of the val scene
    assert split_sha256(again, "val") != base[2]


# ---------------------------------------------------------------------- world stage


def test_world_resume_on_other_data_is_refused_with_both_checksums(data, tmp_path, capsys):
    a, b, _ = data
    run = tmp_path / "w"
    assert main(_world(data, run, a, 2, "--preset", "tiny")) == 0
    before = _tree_sha(run)
    capsys.readouterr()
    assert main(_world(data, run, b, 3, "--resume")) == 1
    err = capsys.readouterr().err.strip()
    old, new = _sums(a), _sums(b)
    assert err.startswith(f"occtens train: error: {run / 'run.json'}: --data is not the data this run trained on")
    assert f"data checksum {old['data_sha256'][:12]} (index {old['index_sha256'][:12]})" in err
    assert f"--data {b} has data checksum {new['data_sha256'][:12]} (index {new['index_sha256'][:12]})" in err
    assert "--retokenize" in err and len(err.splitlines()) == 1
    assert _tree_sha(run) == before  # refused before the token caches, run.json or a checkpoint changed


def test_world_retokenize_continues_on_the_new_tokens(data, tmp_path, capsys):
    a, b, _ = data
    run = tmp_path / "w"
    assert main(_world(data, run, a, 2, "--preset", "tiny")) == 0
    capsys.readouterr()
    assert main(_world(data, run, b, 3, "--resume", "--retokenize")) == 0
    out = capsys.readouterr().out
    assert "[world] --retokenize: the run trained on data checksum" in out
    assert f"re-tokenizing split 'train' of {b}" in out and f"re-tokenizing split 'val' of {b}" in out
    idx_b = SceneIndex.load(b)
    m = load_token_cache(run / "tokens" / "train", load_tokenizer(run / "tokenizer"),
                         data_sha256=split_sha256(idx_b, "train"))
    assert m["num_frames"] == 3 * 6 and [e["name"] for e in m["scenes"]] == idx_b.splits["train"]
    assert _step(run) == 3
    record = json.loads((run / "run.json").read_text())
    assert record["inputs"] == _sums(b)
    assert [i["data_sha256"] for i in record["invocations"]] == [_sums(a)["data_sha256"], _sums(b)["data_sha256"]]


def test_world_resume_on_the_same_data_reuses_the_cache(data, tmp_path, capsys):
    a, _, _ = data
    run = tmp_path / "w"
    assert main(_world(data, run, a, 2, "--preset", "tiny")) == 0
    manifest = (run / "tokens" / "train" / "manifest.json").read_bytes()
    capsys.readouterr()
    assert main(_world(data, run, a, 3, "--resume")) == 0
    assert "re-tokenizing" not in capsys.readouterr().out
    assert (run / "tokens" / "train" / "manifest.json").read_bytes() == manifest
    assert _step(run) == 3


def test_world_fresh_start_in_a_trained_folder_is_refused_before_writing(data, tmp_path, capsys):
    a, b, _ = data
    run = tmp_path / "w"
    assert main(_world(data, run, a, 2, "--preset", "tiny")) == 0
    before = _tree_sha(run)
    assert main(_world(data, run, b, 2, "--preset", "tiny", "--retokenize")) == 1
    assert "already holds a training run; pass --resume" in capsys.readouterr().err
    assert _tree_sha(run) == before


def test_token_cache_refuses_other_or_unrecorded_data(data, tmp_path):
    a, _, _ = data
    run = tmp_path / "w"
    assert main(_world(data, run, a, 1, "--preset", "tiny")) == 0
    cache, tok = run / "tokens" / "train", load_tokenizer(run / "tokenizer")
    want = split_sha256(SceneIndex.load(a), "train")
    assert load_token_cache(cache, tok, data_sha256=want)["data_sha256"] == want
    with pytest.raises(StaleTokenCacheError, match=f"tokens were made from other data \\(data checksum {want[:12]}, "
                                                   "the data now has 000000000000\\)"):
        load_token_cache(cache, tok, data_sha256="0" * 64)
    m = json.loads((cache / "manifest.json").read_text())
    del m["data_sha256"]  # a cache made before caches recorded their data
    (cache / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StaleTokenCacheError, match="made before token caches recorded their data"):
        load_token_cache(cache, tok, data_sha256=want)


# ---------------------------------------------------------------------- tokenizer stage


def test_tokenizer_resume_on_other_data_needs_allow_new_data(data, tmp_path, capsys):
    a, b, _ = data
    run = tmp_path / "t"
    base = ["train", "tokenizer", "--out", str(run), *QUIET]
    assert main(base + ["--preset", "tiny", "--data", str(a), "--max-steps", "2"]) == 0
    before = _tree_sha(run)
    capsys.readouterr()
    assert main(base + ["--data", str(b), "--max-steps", "3", "--resume"]) == 1
    err = capsys.readouterr().err
    old, new = _sums(a), _sums(b)
    assert old["data_sha256"][:12] in err and new["data_sha256"][:12] in err and "--allow-new-data" in err
    assert _tree_sha(run) == before
    assert main(base + ["--data", str(b), "--max-steps", "3", "--resume", "--allow-new-data"]) == 0
    assert "[tokenizer] --allow-new-data: the run trained on data checksum" in capsys.readouterr().out
    assert json.loads((run / "run.json").read_text())["inputs"] == new
    assert main(base + ["--data", str(b), "--max-steps", "4", "--resume"]) == 0  # now b is the run's data


# ---------------------------------------------------------------------- one trainer per folder


def test_run_lock_is_exclusive_and_names_its_holder(tmp_path):
    run = tmp_path / "r"
    with RunLock(run) as lock:
        assert (run / LOCK_FILE).read_text().split()[0] == str(os.getpid())
        with pytest.raises(RunLockedError, match=f"another trainer \\(PID {os.getpid()}\\) is using run folder"):
            RunLock(run).acquire()  # a second open file description conflicts even in this process
        with pytest.raises(RunLockedError, match="another trainer"):
            with hold_run_lock(run):
                pass
    assert not lock.held and (run / LOCK_FILE).read_text() == ""  # no stale PID left behind
    with hold_run_lock(run) as outer:
        assert outer is not None and outer.held
        with hold_run_lock(str(run)) as inner:  # re-entrant (the world stage locks, then the trainer path)
            assert inner is None and outer.held
        assert outer.held
    assert not outer.held
    (tmp_path / "f").write_text("x")
    with pytest.raises(RunLockedError, match="is a file, not a folder"):
        RunLock(tmp_path / "f").acquire()


def test_second_trainer_is_refused_and_kill_9_frees_the_folder(data, tmp_path, capsys):
    """A real trainer in another process holds the folder; a second one is refused with its PID and
    writes nothing; after SIGKILL the folder can be trained again."""
    a, _, _ = data
    run = tmp_path / "t"
    args = ["train", "tokenizer", "--preset", "tiny", "--data", str(a), "--out", str(run), "--max-steps", "100000",
            *QUIET]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    first = subprocess.Popen([sys.executable, "-m", "occtens.cli", *args], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        while not ((run / "checkpoints" / "latest").is_file()
                   and (run / LOCK_FILE).read_text().split()[:1] == [str(first.pid)]):
            assert first.poll() is None, first.stderr.read() if first.stderr else ""
            assert time.monotonic() < deadline, "the first trainer did not start"
            time.sleep(0.2)
        capsys.readouterr()
        assert main(args + ["--resume"]) == 1
        err = capsys.readouterr().err.strip()
        assert err == (f"occtens train: error: {run / LOCK_FILE}: another trainer (PID {first.pid}) is using run "
                       f"folder {run}; wait for it to end or choose another --out")
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == -signal.SIGKILL
    with RunLock(run):  # the kernel released the dead process's lock
        pass
    assert main(args + ["--resume", "--max-minutes", "0.000001"]) == 0  # one more step, then stops
    assert "stopped by max_minutes" in capsys.readouterr().out
