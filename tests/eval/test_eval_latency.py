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
