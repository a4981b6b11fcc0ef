"""``occtens bench suite``: the planned runs (dry run), and a real tiny run's JSONs and summary."""

from __future__ import annotations

import json

import pytest
import torch

from occtens import precision
from occtens.bench import suite
from occtens.cli import main


def _suite(argv: list[str]) -> int:
    return main(["bench", "suite", *argv])


def test_dry_run_plans_every_latency_figure(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: True)  # a CPU with bf16 instructions (the dev machine's)
    assert _suite(["--out", str(tmp_path / "s"), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [ln.split(":")[0] for ln in lines]
    # paper + cpu in fp32 and bf16 with comparisons, 4 scale counts, 2 presets x 3 batches, 3 variants
    assert len(lines) == 4 + 4 + 6 + 3 and not (tmp_path / "s").exists()
    assert names[:4] == ["headline_paper_tens_fp32_b1", "headline_paper_tens_bf16_b1", "headline_cpu_tens_fp32_b1",
                         "headline_cpu_tens_bf16_b1"]
    assert "--ntp-frames 1" in lines[0] and "--no-compare" not in lines[0] and "--ntp-frames" not in lines[2]
    assert [n for n in names if n.startswith("scales_")] == [f"scales_cpu-scales{n}_tens_bf16_b1" for n in (2, 4, 6, 8)]
    assert "batch_paper_tens_bf16_b4" in names and "batch_cpu_tens_bf16_b2" in names
    assert lines[-1].endswith("--no-pose --no-compare") and "--threads 2 " in lines[-1]
    assert _suite(["--out", str(tmp_path), "--dry-run", "--ntp-frames", "paper"]) == 1
    assert "--ntp-frames: 'paper' is not PRESET=FRAMES" in capsys.readouterr().err  # one line, no traceback


def test_a_cpu_without_native_bf16_runs_fp32_only(tmp_path, capsys, monkeypatch):
    """There bf16 is tens of times slower than fp32: left out, with a note, unless --allow-slow-bf16."""
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: False)
    assert _suite(["--out", str(tmp_path / "s"), "--dry-run"]) == 0
    cap = capsys.readouterr()
    names = [ln.split(":")[0] for ln in cap.out.splitlines()]
    assert names[:2] == ["headline_paper_tens_fp32_b1", "headline_cpu_tens_fp32_b1"] and len(names) == 2 + 4 + 6 + 3
    assert not any("bf16" in n for n in names) and "scales_cpu-scales2_tens_fp32_b1" in names
    assert "bf16 left out" in cap.err and "--scaling-dtype: fp32" in cap.err
    assert _suite(["--out", str(tmp_path / "s"), "--dry-run", "--dtypes", "bf16"]) == 0  # nothing left: fp32
    assert capsys.readouterr().out.splitlines()[0].startswith("headline_paper_tens_fp32_b1")
    assert _suite(["--out", str(tmp_path / "s"), "--dry-run", "--allow-slow-bf16"]) == 0
    cap = capsys.readouterr()
    assert "headline_paper_tens_bf16_b1" in cap.out and not cap.err


@pytest.mark.slow  # two fresh interpreters running bench latency: ~10 s
def test_tiny_suite_writes_jsons_and_summary(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(suite, "matmul_peak_gflops", lambda dtype, threads: 100.0)  # no 2048^3 matmuls in a test
    monkeypatch.setattr(suite, "attention_gflops", lambda dtype, threads: 40.0)
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: True)  # the batch run in bf16 on any CPU (tiny: fast)
    out = tmp_path / "suite"
    assert _suite(["--out", str(out), "--threads", "1", "--presets", "tiny", "--dtypes", "fp32", "--scales", "",
                       "--batches", "2", "--variants", "", "--ntp-frames", "tiny=1", "--repeats", "1",
                       "--warmup", "0"]) == 0
    head = json.loads((out / "headline_tiny_tens_fp32_b1.json").read_text())
    batch = json.loads((out / "batch_tiny_tens_bf16_b2.json").read_text())
    assert head["group"] == "headline" and head["ntp_frames_timed"] == 1 and "nocache_ratio" in head
    assert batch["batch"] == 2 and batch["dtype"] == "bf16" and "ntp_ratio" not in batch
    md = (out / "summary.md").read_text()
    cpu = f"CPU {torch.backends.cpu.get_cpu_capability()}, native bf16 yes"  # what the (pretended) check said
    assert md.startswith(f"# Forecast latency suite (1 threads, {cpu})")
    pct = 100 * head["gflop"] / head["total_s"] / 100.0  # the mocked peak: 100 GFLOP/s
    gen_pct = 100 * head["gflop_per_stage"]["generate"] / head["generate_s"] / 100.0
    assert (f"| headline | tiny | tens | fp32 | 1 | {head['encode_s']:.3f} | {head['generate_s']:.3f} | "
            f"{head['decode_s']:.3f} | {head['total_s']:.3f} | {head['tokens']} | {head['gflop']:.1f} | {pct:.1f} | "
            f"{gen_pct:.1f} | {head['ntp_ratio']:.1f}* |") in md
    assert f"Goals, tiny in its faster dtype (fp32): total {head['total_s']:.3f} s" in md
    assert (f"NTP {head['ntp_ratio']:.1f}x (generation alone {head['ntp_generate_ratio']:.1f}x) >= 10x: "
            f"{head['ntp_ratio'] >= 10}") in md
    gen, att = head["gflop_per_stage"]["generate"], head["attention_gflop"]["generate"]
    assert (f"the counted FLOPs alone take {head['gflop'] / 100:.2f} s in all, {gen / 100:.2f} s for the generation "
            f"({att:.0f} of its {gen:.0f} GFLOP attention). At the fp32 attention kernel's 40 GFLOP/s measured here, "
            f"that attention alone takes {att / 40:.2f} s.") in md
    assert "Attention kernel (SDPA, 625 queries x 13770 keys, 4 heads of 32): fp32 40 GFLOP/s, bf16 40 GFLOP/s" in md
    assert f"| 2 | bf16 | {batch['total_s']:.3f} |" in md  # the batch table
    # the summary again from the JSONs alone: the same text; a missing JSON is named
    (out / "summary.md").unlink()
    # (without --dtypes: the dtypes the run measured are recorded beside its matmul peaks)
    args = ["--out", str(out), "--threads", "1", "--presets", "tiny", "--scales", "", "--batches", "2",
            "--variants", "", "--ntp-frames", "tiny=1", "--summary-only"]
    assert _suite(args) == 0 and (out / "summary.md").read_text() == md
    (out / "batch_tiny_tens_bf16_b2.json").unlink()
    capsys.readouterr()
    assert _suite(args) == 1
    assert "batch_tiny_tens_bf16_b2.json: missing (was the suite run into" in capsys.readouterr().err


def test_the_bound_at_the_matmul_peak_by_hand():
    """The paper preset's AVX2 record: 732 GFLOP at 164 GFLOP/s is 4.46 s, its generation's 321 are 1.96 s."""
    r = {"dtype": "fp32", "gflop": 732.0, "gflop_per_stage": {"generate": 321.0}, "attention_gflop": {"generate": 248.0}}
    assert suite._bound(r, 164.0) == ("Bound at the fp32 matmul peak (164 GFLOP/s): the counted FLOPs alone take "
                                      "4.46 s in all, 1.96 s for the generation (248 of its 321 GFLOP attention).")
    del r["attention_gflop"]  # a record written before the split: the bound without it
    assert suite._bound(r, 164.0).endswith("1.96 s for the generation.")
    assert suite._bound(r, None) == "" and suite._bound({"dtype": "fp32", "gflop": 1.0}, 164.0) == ""
    r["attention_gflop"] = {"generate": 248.0}  # with the attention kernel's rate: 248 GFLOP at 66 GFLOP/s is 3.76 s
    assert suite._bound(r, 164.0, 66.0).endswith(
        "(248 of its 321 GFLOP attention). At the fp32 attention kernel's 66 GFLOP/s measured here, that attention "
        "alone takes 3.76 s.")


def test_the_attention_rate_is_sdpa_at_the_paper_presets_largest_call():
    """The shape is stack 1's finest scale (25^2 queries) against a full 10-frame window of the paper preset's
    1377-token frames; the rate is a positive number of GFLOP/s."""
    from occtens.presets import get_preset

    w = get_preset("paper").world
    assert suite.ATTENTION_SHAPE == (w.heads, w.scales[-1] ** 2, w.context_frames * w.tokens_per_frame,
                                     w.width // w.heads)
    assert suite.attention_gflops("fp32", 1, repeats=1) > 0
