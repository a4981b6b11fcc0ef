"""`occtens bench latency`: one JSON object with the fields the ablation table reads, consistent ratios."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from occtens import precision
from occtens.bench import _world, attention_gflop, count_gflop, forecast_setup
from occtens.precision import cpu_bf16_native, cpu_model
from occtens.cli import main
from occtens.presets import get_preset
from occtens.world.config import EgoPriors

KEYS = {"preset", "variant", "dtype", "threads", "device", "encode_s", "generate_s", "decode_s", "total_s",
        "ntp_total_s", "nocache_total_s", "ntp_ratio", "nocache_ratio", "tokens", "gflop", "peak_rss_mib",
        "cpu_model", "cpu_capability", "cpu_bf16_native"}


def test_latency_json(capsys):
    assert main(["bench", "latency", "--preset", "tiny", "--repeats", "1", "--warmup", "0", "--json",
                 "--threads", "1", "--ntp-frames", "1"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert KEYS <= set(r)
    assert r["preset"] == "tiny" and r["variant"] == "tens" and r["threads"] == 1 and r["ntp_frames_timed"] == 1
    assert math.isclose(r["ntp_ratio"], r["ntp_total_s"] / r["total_s"])
    assert math.isclose(r["nocache_ratio"], r["nocache_total_s"] / r["total_s"])
    assert math.isclose(r["ntp_generate_ratio"], r["ntp_generate_s"] / r["generate_s"])
    assert math.isclose(r["nocache_generate_ratio"], r["nocache_generate_s"] / r["generate_s"])
    assert r["ntp_generate_s"] < r["ntp_total_s"] and r["nocache_generate_s"] < r["nocache_total_s"]
    # recomputing every step from scratch is more work, attention and the rest
    assert r["nocache_gflop_generate"] > r["gflop_per_stage"]["generate"]
    assert r["nocache_attention_gflop_generate"] > r["attention_gflop"]["generate"]
    assert r["tokens"] == 2 * (1 + 1 + 4 + 16) and r["gflop"] > 0 and r["peak_rss_mib"] > 0
    assert r["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and r["cpu_bf16_native"] == cpu_bf16_native()
    assert r["cpu_model"] == cpu_model()
    for k in ("encode_s", "generate_s", "decode_s"):
        assert 0 < r[k] <= r["total_s"]
    for stage, ops in r["gflop_by_op"].items():  # the per-operator split adds up to each stage's count
        assert math.isclose(sum(ops.values()), r["gflop_per_stage"][stage], rel_tol=1e-9)
    assert 0 < r["attention_gflop"]["generate"] < r["gflop_per_stage"]["generate"]
    assert r["attention_gflop"]["encode"] == 0 == r["attention_gflop"]["decode"]  # convolutions, codebook mm


def test_latency_with_overrides_times_that_scale_list(capsys):
    """``--set tokenizer.scales=[1,4]``: the tiny preset with two scales instead of (1, 2, 4), timed and recorded
    (the scale-count ablation rows of a preset other than ``cpu-scalesN``)."""
    assert main(["bench", "latency", "--preset", "tiny", "--set", "tokenizer.scales=[1,4]", "--repeats", "1",
                 "--warmup", "0", "--json", "--threads", "1", "--no-compare"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["preset"] == "tiny" and r["overrides"] == ["tokenizer.scales=[1,4]"] and r["scales"] == [1, 4]
    assert r["tokens"] == 2 * (1 + 1 + 16)  # 2 frames of a pose token and scales 1 x 1 + 4 x 4
    assert main(["bench", "latency", "--preset", "tiny", "--set", "tokenizer.scales=[1,4]", "--repeats", "1",
                 "--warmup", "0", "--threads", "1", "--no-compare"]) == 0
    assert capsys.readouterr().out.startswith("tiny --set tokenizer.scales=[1,4] tens fp32 on cpu")


def test_latency_text_with_the_comparisons(capsys):
    """The NTP and no-cache comparisons as ratios of the whole forecast and of the generation alone."""
    assert main(["bench", "latency", "--preset", "tiny", "--repeats", "1", "--warmup", "0", "--threads", "1",
                 "--ntp-frames", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    ntp = next(ln for ln in lines if ln.startswith("  NTP "))
    nocache = next(ln for ln in lines if ln.startswith("  without KV cache "))
    assert "x (timed on 1 frames, scaled); its generation " in ntp and ntp.endswith("x")
    assert "x; its generation " in nocache
    uncached, cached = nocache.split("(")[-1].rstrip(")").split(" GFLOP against ")
    assert float(uncached) > float(cached) > 0


def test_count_gflop_by_op_against_the_formulas():
    """One attention call and one linear layer, counted: 4 B h L S d for QK^T and PV, 2 M K N for the linear."""
    B, h, L, S, d, K, N = 2, 3, 5, 7, 8, 24, 40
    q, k, v = torch.randn(B, h, L, d), torch.randn(B, h, S, d), torch.randn(B, h, S, d)
    lin = torch.nn.Linear(K, N)

    def f(x):
        return torch.nn.functional.scaled_dot_product_attention(q, k, v), lin(x)

    by_op: dict[str, float] = {}
    with torch.no_grad():
        _, total = count_gflop(f, torch.randn(L, K), by_op)
    assert math.isclose(attention_gflop(by_op), 4 * B * h * L * S * d / 1e9)
    assert math.isclose(by_op["aten.addmm"], 2 * L * K * N / 1e9)
    assert math.isclose(total, sum(by_op.values()))


@pytest.mark.parametrize("native", [True, False])
def test_latency_text_for_a_variant(capsys, monkeypatch, native):
    """The text names the CPU; bf16 on a CPU without native bf16 is warned about on stderr, not refused."""
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: native)
    assert main(["bench", "latency", "--preset", "tiny", "--variant", "nondecomposed", "--no-pose", "--repeats", "1",
                 "--warmup", "0", "--no-compare", "--dtype", "bf16"]) == 0
    cap = capsys.readouterr()
    assert "tiny nondecomposed+no-pose bf16" in cap.out and "NTP" not in cap.out and "of which attention" in cap.out
    assert f"native bf16 {'yes' if native else 'no'}" in cap.out
    assert ("no native bf16" in cap.err) == (not native)


def test_no_pose_timing_model_of_a_preset_with_priors():
    """The cpu preset has the ego-motion priors, which read the pose token: its no-pose timing model drops
    them with it (building it used to fail validation), and keeps every other size."""
    ego = EgoPriors(warp_prior=True, motion_prior=True, pose_head="gaussian", motion_prior_order=2)
    cfg = dataclasses.replace(get_preset("tiny").world, ego_priors=ego)
    m = _world(cfg, "tens", False, torch.device("cpu"))
    assert not m.cfg.pose_token and m.cfg.ego_priors is None  # every one of these priors reads the pose
    assert m.cfg.tokens_per_frame == cfg.tokens_per_frame - 1
    assert dataclasses.replace(m.cfg, pose_token=True, ego_priors=ego) == cfg
    assert _world(cfg, "nondecomposed", True, torch.device("cpu")).cfg.reads_warp_prior


def _attention_gflop_by_formula(cfg, H: int, F: int, B: int = 1) -> float:
    """The attention FLOPs of a cached TENS forecast, counted from the layout alone (docs/architecture.md:
    Generation): 4 x width FLOPs per (query, key) pair and layer, a query seeing the keys up to its block's
    end; a run of consecutive blocks shorter than 64 is one call over the run's keys (layers.SMALL_BLOCK)."""
    N, ends, C = cfg.tokens_per_frame, list(cfg.frame_block_ends), cfg.context_frames

    def pairs(block_ends, q_offset):
        runs = []  # [first query, last end, small]
        start = 0
        for e in block_ends:
            small = e - start < 64
            if small and runs and runs[-1][2]:
                runs[-1][1] = e
            else:
                runs.append([start, e, small])
            start = e
        return sum((e - s) * (q_offset + e) for s, e, _ in runs)

    def frames(T):  # block ends of T consecutive frames in stack 1
        return [t * N + e for t in range(T) for e in ends]

    stack1 = pairs(frames(H), 0)  # the history, prefilled
    stack2 = N * N  # the last history frame's guidance
    gen_frame = N * N + sum((e - s) * (N + e) for s, e in zip([0] + ends[:-1], ends))  # guidance prefill + blocks
    stack3, n, keep = 0, H, cfg.history
    for f in range(F):
        if n == C:  # the window slides: the last `keep` frames are prefilled again, and the
            stack1 += pairs(frames(keep), 0)  # last kept frame's guidance is computed afresh
            stack2 += N * N
            n = keep
        stack3 += gen_frame
        if f == F - 1:
            break
        stack1 += pairs(ends, n * N)
        stack2 += N * N
        n += 1
    layers = (cfg.temporal_layers * stack1 + cfg.spatial_layers * stack2 + cfg.generation_layers * stack3)
    return 4 * cfg.width * B * layers / 1e9


@pytest.mark.parametrize("preset", ["tiny", "cpu"])
def test_the_generations_attention_gflop_is_the_block_prefix_count(preset):
    """What FlopCounterMode counts in a forecast's attention equals what the block-prefix layout allows (a
    hand count from the config): the KV caches are read up to their filled prefix, never in full, and the
    sliding window (the `cpu` preset's 6-frame context holds 4 + 6 frames only by sliding) re-prefills."""
    su = forecast_setup(preset, batch=1)
    with torch.no_grad():
        x, _ = count_gflop(su.stages[0][1], su.inputs)
        by_op: dict[str, float] = {}
        count_gflop(su.stages[1][1], x, by_op)
    expected = _attention_gflop_by_formula(su.model.cfg, su.history, su.future)
    assert math.isclose(attention_gflop(by_op), expected, rel_tol=1e-9), (attention_gflop(by_op), expected)
