"""Two torchrun "nodes" on one machine: the README's two-node line (static rendezvous with
``--nnodes 2 --node_rank 0|1 --master_addr --master_port``), one gloo process per node.

What is promised and checked here: two nodes of one process each are the same run as one node of
two processes (the same ranks, the same shards, the same all-reduce: bit for bit for the
tokenizer); for the world model, also the one-process run at the same global batch (to the
round-off of a 2-way all-reduce, as tests/world/test_world_train.py explains); and a node that dies
mid-run makes the other exit with an error within a bounded time instead of waiting forever.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_tiny_data import make_tiny_index  # noqa: E402

from occtens.presets import get_preset  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
RUN_TIMEOUT_S = 300
# how long the surviving node may take to notice a dead peer and exit (gloo sees the closed socket
# at its next collective, well under a second of training away)
DEAD_PEER_EXIT_S = 120


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _occtens(*args: str) -> list[str]:
    return ["-m", "occtens.cli", *args, "--no-progress", "--no-tensorboard"]


def _node(rank: int, port: int, args: list[str]) -> subprocess.Popen:
    """One node's torchrun, in its own session so that it (and only it) can be killed whole."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node_rank", str(rank),
           "--nproc_per_node", "1", "--master_addr", "127.0.0.1", "--master_port", str(port), *args]
    return subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid``, from the parent ids in /proc/*/stat (Linux): torchrun starts each
    worker in a session of its own, so killing the agent's process group would leave the worker running."""
    parent: dict[int, int] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                stat = Path(f"/proc/{name}/stat").read_text()
            except OSError:
                continue
            parent[int(name)] = int(stat[stat.rindex(")") + 2:].split()[1])  # the field after the state
    out: list[int] = []
    todo = [pid]
    while todo:
        here = todo.pop()
        kids = [c for c, p in parent.items() if p == here]
        out.extend(kids)
        todo.extend(kids)
    return out


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL a node started by _node, as a machine that dies: its torchrun agent and its worker at once."""
    for pid in [*_descendants(proc.pid), proc.pid]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.communicate(timeout=60)


def _two_nodes(args: list[str]) -> None:
    """Run ``args`` on two nodes; both must finish with exit code 0."""
    port = _free_port()
    nodes = [_node(r, port, args) for r in (0, 1)]
    try:
        outs = [p.communicate(timeout=RUN_TIMEOUT_S) for p in nodes]
    finally:
        for p in nodes:
            if p.poll() is None:
                _kill(p)
    for r, (p, (_, err)) in enumerate(zip(nodes, outs)):
        assert p.returncode == 0, f"node {r}: exit {p.returncode}\n{err[-3000:]}"


def _run(cmd: list[str]) -> None:
    p = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stderr[-3000:]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A tiny index (2 train scenes + 1 val of 8 frames) and a 2-step tiny tokenizer run (one process)."""
    root = tmp_path_factory.mktemp("two_nodes")
    index = make_tiny_index(root / "data", get_preset("tiny").tokenizer.grid_spec(), train_scenes=2, val_scenes=1,
                            frames=8)
    _run([sys.executable, *_occtens("train", "tokenizer", "--preset", "tiny", "--data", str(index),
                                    "--out", str(root / "tok"), "--max-steps", "2")])
    return index, root / "tok"


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(run / "model.safetensors")


# the tokenizer's batch-level loss terms (Lovasz, geo / sem scal) are computed per rank, as in every
# public DDP implementation of them, so only a run without them is one process's run at the same
# global batch; the per-voxel cross-entropy and the VQ term average over ranks exactly. And AdamW's
# first steps are m / sqrt(v) = +-1 whatever a gradient's size: the convolution biases in front of a
# one-channel-per-group GroupNorm have a true gradient of zero, so their float round-off (which a
# 2-way all-reduce changes) would move them by a full learning rate either way; a larger eps keeps
# such round-off a round-off (1e-5 is far below every real gradient here)
PER_SAMPLE_LOSS = ["--set", "tokenizer_recipe.loss.lovasz=0", "--set", "tokenizer_recipe.loss.geo_scal=0",
                   "--set", "tokenizer_recipe.loss.sem_scal=0", "--set", "tokenizer_train.eps=0.00001"]


@pytest.mark.slow
def test_two_nodes_train_the_tokenizer_as_one_node_of_two_processes_and_as_one_process(tiny_data, tmp_path):
    index, _ = tiny_data
    train = ["train", "tokenizer", "--preset", "tiny", "--data", str(index), "--max-steps", "2", "--batch-size", "2",
             *PER_SAMPLE_LOSS]
    _two_nodes(_occtens(*train, "--out", str(tmp_path / "nodes")))
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
          *_occtens(*train, "--out", str(tmp_path / "procs"))])
    _run([sys.executable, *_occtens(*train, "--out", str(tmp_path / "one"))])
    a, b, one = _weights(tmp_path / "nodes"), _weights(tmp_path / "procs"), _weights(tmp_path / "one")
    assert set(a) == set(b) == set(one) and all(torch.equal(a[k], b[k]) for k in a)
    # one process at the same global batch: the same weights to the round-off of a 2-way all-reduce
    for k in a:
        torch.testing.assert_close(a[k], one[k], atol=1e-5, rtol=1e-4)
    from occtens.train.checkpoint import latest_checkpoint, load_checkpoint

    ck = load_checkpoint(latest_checkpoint(tmp_path / "nodes" / "checkpoints"))
    assert ck["step"] == 2 and ck["world_size"] == 2 and len(ck["ranks"]) == 2


@pytest.mark.slow
def test_two_nodes_train_the_world_model_as_one_process(tiny_data, tmp_path):
    index, tok = tiny_data
    train = ["train", "world", "--preset", "tiny", "--data", str(index), "--tokenizer", str(tok),
             "--max-steps", "2", "--batch-size", "2"]
    _two_nodes(_occtens(*train, "--out", str(tmp_path / "nodes")))
    _run([sys.executable, *_occtens(*train, "--out", str(tmp_path / "one"))])
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "nodes")
    assert set(a) == set(b) and a
    for k in a:
        torch.testing.assert_close(b[k], a[k], atol=1e-5, rtol=1e-4)
    from occtens.world import load_world

    load_world(tmp_path / "nodes")  # the two-node export is a complete, loadable model


@pytest.mark.slow
def test_a_killed_node_makes_the_other_exit_with_an_error(tiny_data, tmp_path):
    index, _ = tiny_data
    out = tmp_path / "run"
    args = _occtens("train", "tokenizer", "--preset", "tiny", "--data", str(index), "--out", str(out),
                    "--max-steps", "100000", "--batch-size", "2", "--set", "tokenizer_train.log_every=1")
    port = _free_port()
    nodes = [_node(r, port, args) for r in (0, 1)]
    try:
        metrics = out / "metrics.csv"
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while time.monotonic() < deadline and all(p.poll() is None for p in nodes):
            if metrics.is_file() and len(metrics.read_text().splitlines()) >= 3:  # header + 2 logged steps
                break
            time.sleep(0.2)
        assert all(p.poll() is None for p in nodes), [p.communicate()[1][-2000:] for p in nodes if p.poll() is not None]
        assert metrics.is_file(), "no step was logged before the deadline"
        _kill(nodes[1])  # node 1 dies mid-run: its agent and its worker, at once
        t0 = time.monotonic()
        try:
            _, err = nodes[0].communicate(timeout=DEAD_PEER_EXIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"node 0 still running {DEAD_PEER_EXIT_S} s after node 1 was killed (a hang)")
        waited = time.monotonic() - t0
    finally:
        for p in nodes:
            if p.poll() is None:
                _kill(p)
    assert nodes[0].returncode != 0 and waited < DEAD_PEER_EXIT_S
    # the worker's gloo collective names the lost peer, and torchrun names the failed command
    assert "peer" in err and "occtens.cli FAILED" in err, err[-3000:]
    assert not (out / "model.safetensors").exists()  # no export from a half-finished run
