"""`occtens eval table --ablation`: the paper's ablation layout from hand-made forecast and latency JSONs."""

from __future__ import annotations

import json
import re

import pytest

from occtens.cli import main


def _forecast(miou: list[float], iou: list[float]) -> dict:
    heads = {"1s": 1, "2s": 3, "3s": 5}
    rep = {"protocol": "occworld", "history": 4, "future": 6, "num_windows": 12, "headline_steps": heads,
           "miou": [0.0] * 6, "predictor": "tensformer:x", "poses": "predicted",
           "miou_avg": sum(miou) / 3, "iou_avg": sum(iou) / 3}
    for h, m, i in zip(heads, miou, iou):
        rep[f"miou_{h}"], rep[f"iou_{h}"] = m, i
    return rep


def _latency(variant: str, total: float, preset: str = "cpu") -> dict:
    return {"preset": preset, "variant": variant, "dtype": "bf16", "threads": 2, "device": "cpu", "batch": 1,
            "encode_s": 0.1, "generate_s": total - 0.2, "decode_s": 0.1, "total_s": total}


def _write(tmp_path, name: str, obj: dict) -> str:
    path = tmp_path / name
    path.write_text(json.dumps(obj))
    return str(path)


def _fails(argv: list[str], capsys, match: str) -> bool:
    """The CLI exits non-zero with an error line matching ``match`` (it turns ValueErrors into that line)."""
    code = main(argv)
    err = capsys.readouterr().err
    return code != 0 and re.search(match, err) is not None


EXPECTED = """## Ablations (occworld protocol, history 4, future 6, 12 windows)

| Method | mIoU (%) 1s | mIoU (%) 2s | mIoU (%) 3s | mIoU Avg. | IoU (%) 1s | IoU (%) 2s | IoU (%) 3s | IoU Avg. | Latency (s) | Latency setting |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
| TENS (temporal next-scale) | 30.00 | 20.00 | 10.00 | 20.00 | 40.00 | 35.00 | 30.00 | 35.00 | 0.562 | cpu bf16, 2 threads, batch 1, cpu |
| NTP (next-token) | not trained | - | - | - | - | - | - | - | 5.130 | cpu bf16, 2 threads, batch 1, cpu |
| No pose aggregation | 28.00 | 19.00 | 10.00 | 19.00 | 39.00 | 33.00 | 27.00 | 33.00 | - | - |
| 4 scales | not trained | - | - | - | - | - | - | - | 0.400 | cpu-scales4 bf16, 2 threads, batch 1, cpu (AMD EPYC 9B14, AVX512) |
"""


def test_ablation_table_exact(tmp_path):
    files = {
        # given out of the paper's order: the table puts the rows in it
        "scales4": _write(tmp_path, "lat_s4.json", {**_latency("tens", 0.4, "cpu-scales4"),
                                                     "cpu_model": "AMD EPYC 9B14", "cpu_capability": "AVX512"}),
        "no-pose": _write(tmp_path, "fc_np.json", _forecast([28, 19, 10], [39, 33, 27])),
        "ntp": _write(tmp_path, "lat_ntp.json", _latency("ntp", 5.13)),
    }
    tens = [_write(tmp_path, "fc_tens.json", _forecast([30, 20, 10], [40, 35, 30])),
            _write(tmp_path, "lat_tens.json", _latency("tens", 0.562))]
    out = tmp_path / "ablation.md"
    args = [f"{k}={v}" for k, v in files.items()] + [f"tens={p}" for p in tens]
    assert main(["eval", "table", "--ablation", *args, "--out", str(out)]) == 0
    assert out.read_text() == EXPECTED


@pytest.mark.parametrize("spec, obj, match", [
    ("ntp", _latency("tens", 1.0), "variant 'tens' .* row 'ntp'"),  # a mislabelled file
    ("scales2", _latency("tens", 1.0, "cpu"), "preset \\*scales2"),
    ("big", _latency("tens", 1.0), "unknown ablation row"),
    ("tens", {"something": 1}, "neither a forecast report"),
])
def test_ablation_table_refuses(tmp_path, capsys, spec, obj, match):
    path = _write(tmp_path, "r.json", obj)
    assert _fails(["eval", "table", "--ablation", f"{spec}={path}", "--out", str(tmp_path / "t.md")], capsys, match)


def test_ablation_table_refuses_two_of_a_kind_and_bad_specs(tmp_path, capsys):
    out = str(tmp_path / "t.md")
    a = _write(tmp_path, "a.json", _latency("tens", 1.0))
    b = _write(tmp_path, "b.json", _latency("tens", 2.0))
    assert _fails(["eval", "table", "--ablation", f"tens={a}", f"tens={b}", "--out", out], capsys,
                  "b.json: a second latency report for row 'tens'")
    assert _fails(["eval", "table", "--ablation", a, "--out", out], capsys, "not ROW=FILE")
    c = _write(tmp_path, "c.json", {**_forecast([1, 1, 1], [1, 1, 1]), "num_windows": 3})
    d = _write(tmp_path, "d.json", _forecast([1, 1, 1], [1, 1, 1]))
    assert _fails(["eval", "table", "--ablation", f"tens={c}", f"ntp={d}", "--out", out], capsys, "differ in protocol")
    assert not (tmp_path / "t.md").exists()
