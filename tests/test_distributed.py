"""occtens.distributed: the backend follows the device, and a CPU tensor is summed through CUDA under NCCL.

torch.distributed is replaced by recording fakes here (this machine has no GPU); the real gloo
paths run in the 2-process tests of tests/train and tests/eval.
"""

from __future__ import annotations

import pytest
import torch

import occtens.distributed as D


class _FakeDist:
    """Records what init_process_group / all_reduce were called with; all_reduce doubles (2 ranks)."""

    def __init__(self, monkeypatch, backend: str = "gloo", initialized: bool = True, world: int = 2):
        self.init_kwargs: dict | None = None
        self.reduced: list[torch.Tensor] = []
        self.state = {"initialized": initialized}
        monkeypatch.setattr(D.dist, "is_available", lambda: True)
        monkeypatch.setattr(D.dist, "is_initialized", lambda: self.state["initialized"])
        monkeypatch.setattr(D.dist, "get_world_size", lambda: world)
        monkeypatch.setattr(D.dist, "get_rank", lambda: 0)
        monkeypatch.setattr(D.dist, "get_backend", lambda: backend)
        monkeypatch.setattr(D.dist, "init_process_group", self._init)
        monkeypatch.setattr(D.dist, "all_reduce", self._all_reduce)

    def _init(self, **kwargs):
        self.init_kwargs = kwargs
        self.state["initialized"] = True

    def _all_reduce(self, t, op=None):
        assert op == D.dist.ReduceOp.SUM
        self.reduced.append(t)
        t.mul_(2)


def test_backend_for_device():
    assert D.backend_for(torch.device("cuda", 1)) == "nccl"
    assert D.backend_for(torch.device("cuda")) == "nccl"
    assert D.backend_for(torch.device("cpu")) == "gloo"


def test_cpu_tensor_under_nccl_goes_through_the_staging_device(monkeypatch):
    fake = _FakeDist(monkeypatch, backend="nccl")
    # the staging device is CUDA on a GPU machine; a CPU stand-in shows the copy-reduce-copy-back path
    monkeypatch.setattr(D, "_staging_device", lambda: torch.device("cpu"))
    t = torch.tensor([1, 2, 3], dtype=torch.int64)
    assert D.all_reduce_sum(t) is t
    assert len(fake.reduced) == 1 and fake.reduced[0] is not t  # a staged copy was reduced ...
    assert t.tolist() == [2, 4, 6]  # ... and copied back into t in place


def test_gloo_reduces_in_place_and_one_process_is_a_no_op(monkeypatch):
    fake = _FakeDist(monkeypatch, backend="gloo")
    t = torch.tensor([1.5, 2.0])
    D.all_reduce_sum(t)
    assert fake.reduced == [t] and fake.reduced[0] is t and t.tolist() == [3.0, 4.0]
    fake.state["initialized"] = False
    u = torch.tensor([5])
    assert D.all_reduce_sum(u).tolist() == [5] and len(fake.reduced) == 1
    assert D.rank_world() == (0, 1)


def test_init_backend_follows_device(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    fake = _FakeDist(monkeypatch, initialized=False)
    env = D.init_distributed("cpu")
    assert fake.init_kwargs == {"backend": "gloo"} and env.device == torch.device("cpu") and env.world_size == 2
    # CUDA visible: cuda = cuda:LOCAL_RANK with NCCL, bound to that device
    fake = _FakeDist(monkeypatch, initialized=False)
    bound: list = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", bound.append)
    env = D.init_distributed("cuda")
    assert fake.init_kwargs == {"backend": "nccl", "device_id": torch.device("cuda", 1)}
    assert env.device == torch.device("cuda", 1) and bound == [torch.device("cuda", 1)]
    fake = _FakeDist(monkeypatch, initialized=False)
    assert D.init_distributed("auto").device == torch.device("cuda", 1) and fake.init_kwargs["backend"] == "nccl"
    with pytest.raises(ValueError, match="LOCAL_RANK"):
        D.init_distributed("cuda:0")  # under torchrun the rank's device is not the user's to pick


def test_init_single_process_devices(monkeypatch):
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    fake = _FakeDist(monkeypatch, initialized=False)
    assert D.init_distributed("cpu") == D.DistEnv()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="CUDA is not available"):
        D.init_distributed("cuda")
    assert D.init_distributed("auto").device == torch.device("cpu")
    for bad in ("tpu", "gpu0", "meta"):
        with pytest.raises(ValueError, match="device must be"):
            D.init_distributed(bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: None)
    assert D.init_distributed("cuda:1").device == torch.device("cuda", 1)
    with pytest.raises(ValueError, match="only 2 CUDA"):
        D.init_distributed("cuda:2")
    assert fake.init_kwargs is None  # one process: no process group


def test_decide_on_main_single_process():
    from occtens.distributed import decide_on_main

    assert decide_on_main(lambda: 41 + 1, True) == 42
    with pytest.raises(ValueError, match="refused"):
        decide_on_main(lambda: (_ for _ in ()).throw(ValueError("refused")), True)
    calls = []
    assert decide_on_main(lambda: calls.append(1), False) is None and calls == []  # not rank 0: never runs
