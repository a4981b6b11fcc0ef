"""time_stages: stage chaining, warm-up exclusion, medians (no timing asserts beyond structure)."""

from __future__ import annotations

import pytest

from occtens.eval.latency import time_stages


def test_stages_chain_and_warmup_excluded():
    calls = []

    def enc(x):
        calls.append(("enc", x))
        return x + 1

    def gen(x):
        calls.append(("gen", x))
        return x * 10

    r = time_stages([("encode", enc), ("generate", gen)], 1, warmup=2, repeats=3)
    assert calls[:2] == [("enc", 1), ("gen", 2)]  # each stage gets the previous output
    assert len(calls) == 2 * (2 + 3)
    assert set(r["median_s"]) == {"encode", "generate", "total"}
    assert all(len(v) == 3 for v in r["runs_s"].values())  # warm-up runs are not kept
    assert r["median_s"]["total"] >= max(r["median_s"]["encode"], r["median_s"]["generate"]) >= 0.0


def test_bad_arguments():
    with pytest.raises(ValueError):
        time_stages([], 0)
    with pytest.raises(ValueError):
        time_stages([("a", lambda x: x), ("a", lambda x: x)], 0)
    with pytest.raises(ValueError):
        time_stages([("a", lambda x: x)], 0, repeats=0)


class _Clock:
    """A fake clock for occtens.eval.latency: ``perf_counter`` advances only when a timed call says so,
    CPU time runs at half the wall clock's rate."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def process_time(self) -> float:
        return self.now / 2


def test_compare_calls_alternates_the_paths_and_takes_medians_after_one_warmup(monkeypatch):
    from types import SimpleNamespace

    from occtens.eval import latency

    clock = _Clock()
    monkeypatch.setattr(latency, "time", SimpleNamespace(perf_counter=clock.perf_counter,
                                                         process_time=clock.process_time))
    order: list[str] = []
    durations = {"old": iter([100.0, 1.0, 3.0, 2.0]), "new": iter([100.0, 4.0, 6.0, 5.0])}  # warm-up first

    def call(name: str):
        def fn() -> None:
            order.append(name)
            clock.now += next(durations[name])
        return fn

    r = latency.compare_calls(call("old"), call("new"), repeats=3)
    assert order == ["old", "new"] * 4  # one warm-up each, then old and new alternately
    assert r == {"wall": (2.0, 5.0), "cpu": (1.0, 2.5)}  # medians of (1, 3, 2) and (4, 6, 5); CPU at half rate
    clock.now = 0.0
    assert latency.time_call(lambda: setattr(clock, "now", clock.now + 7.0), repeats=2, warmup=3) == 7.0


def test_time_call_runs_without_autograd_unless_asked():
    import torch

    w = torch.ones(3, requires_grad=True)
    with pytest.raises(RuntimeError):  # the default: no graph, so no backward
        time_stages([("step", lambda _: (w * 2).sum().backward())], None, warmup=0, repeats=1)
    from occtens.eval.latency import time_call

    assert time_call(lambda: (w * 2).sum().backward(), repeats=2, warmup=1, grad=True) >= 0.0
    assert torch.equal(w.grad, torch.full((3,), 6.0))  # three backward passes of d(2w)/dw = 2
    assert torch.is_grad_enabled()  # the setting is restored
