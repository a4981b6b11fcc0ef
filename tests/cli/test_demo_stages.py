"""The demo's stage bookkeeping and its report tables, on hand-made inputs (no model runs here)."""

from __future__ import annotations

import json

import pytest

from occtens.demo import (DEFAULT_WEIGHTS, DemoError, Stage, StageRunner, check_weights, control_rows, forecast_rows,
                          method_label, per_class_rows, recon_row, weights_fingerprint)


def _writer(path, text, calls):
    def run(runner):
        calls.append(path.name)
        runner.note(f"write {path.name}")
        path.write_text(text)
    return run


def _two_stages(tmp_path, calls, a_text="a", b_text="b"):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    return [Stage("a", _writer(a, a_text, calls), (a,), {"text": a_text}),
            Stage("b", _writer(b, b_text, calls), (b,), {"text": b_text}, after=("a",))]


def _run_all(tmp_path, stages):
    r = StageRunner(tmp_path, len(stages))
    return [r.run(s) for s in stages]


def test_finished_stages_are_reused_and_changed_ones_rerun(tmp_path, capsys):
    calls: list[str] = []
    first = _run_all(tmp_path, _two_stages(tmp_path, calls))
    assert calls == ["a.txt", "b.txt"] and not any(r.reused for r in first)
    rec = json.loads((tmp_path / "stages" / "b.json").read_text())
    assert rec["commands"] == ["write b.txt"] and rec["after"] == {"a": first[0].key}

    again = _run_all(tmp_path, _two_stages(tmp_path, calls))
    assert calls == ["a.txt", "b.txt"] and all(r.reused for r in again)
    assert again[1].commands == ["write b.txt"]  # a reused stage still reports what it ran
    assert "[2/2] b: reused (finished" in capsys.readouterr().out

    # a changed input reruns that stage and every stage downstream of it
    _run_all(tmp_path, _two_stages(tmp_path, calls, a_text="A"))
    assert calls[2:] == ["a.txt", "b.txt"] and (tmp_path / "b.txt").read_text() == "b"

    # a missing output reruns its stage only
    (tmp_path / "b.txt").unlink()
    _run_all(tmp_path, _two_stages(tmp_path, calls, a_text="A"))
    assert calls[4:] == ["b.txt"]


def test_a_failed_stage_leaves_no_record(tmp_path):
    def boom(runner):
        (tmp_path / "half.txt").write_text("partial")
        raise DemoError("stage x failed")

    r = StageRunner(tmp_path, 1)
    with pytest.raises(DemoError, match="stage x"):
        r.run(Stage("x", boom, (tmp_path / "half.txt",)))
    assert not (tmp_path / "stages" / "x.json").exists()
    calls: list[str] = []
    r.run(Stage("x", _writer(tmp_path / "half.txt", "whole", calls), (tmp_path / "half.txt",)))
    assert calls == ["half.txt"] and (tmp_path / "half.txt").read_text() == "whole"

    def silent(runner):
        pass

    with pytest.raises(DemoError, match="without writing .*never.txt"):
        StageRunner(tmp_path, 1).run(Stage("y", silent, (tmp_path / "never.txt",)))


def test_a_failing_command_names_itself(tmp_path):
    r = StageRunner(tmp_path, 1)
    with pytest.raises(DemoError, match=r"exit \d+\): occtens check-data .*missing.json"):
        r.run(Stage("check", lambda run: run.occtens(["check-data", tmp_path / "missing.json"]), (tmp_path,)))


def test_weights_folder_checks_and_fingerprint(tmp_path):
    w = tmp_path / "w"
    with pytest.raises(DemoError, match="folder not found"):
        check_weights(w)
    (w / "tokenizer").mkdir(parents=True)
    for rel in ("config.json", "model.safetensors", "motion_tokenizer.json", "tokenizer/config.json"):
        (w / rel).write_text("{}")
    with pytest.raises(DemoError, match="missing tokenizer/model.safetensors"):
        check_weights(w)
    (w / "tokenizer" / "model.safetensors").write_text("x")
    # present but not weights: the loader every command uses refuses them before any stage runs
    with pytest.raises(DemoError, match=r"^--weights: .*config\.json: not an occtens model config"):
        check_weights(w)
    fp = weights_fingerprint(w)
    (w / "config.json").write_text('{"weights": {"sha256": "other"}}')
    assert weights_fingerprint(w) != fp


def test_shipped_weights_pass_the_check_and_give_their_verified_manifest():
    if not (DEFAULT_WEIGHTS / "MANIFEST.json").is_file():
        pytest.skip(f"no shipped weights at {DEFAULT_WEIGHTS}")
    man = check_weights(DEFAULT_WEIGHTS)
    assert man == json.loads((DEFAULT_WEIGHTS / "MANIFEST.json").read_text())


def _forecast(name, poses, miou, present=(True, True, True)):
    """A forecast report of 6 steps (headlines at 1, 3, 5) with per-class IoU of two classes."""
    return {"predictor": name, "poses": poses, "headline_steps": {"1s": 1, "2s": 3, "3s": 5},
            "miou_1s": miou, "miou_2s": miou - 1, "miou_3s": miou - 2, "miou_avg": miou - 1,
            "iou_1s": 50.0, "iou_2s": 40.0, "iou_3s": 30.0, "iou_avg": 40.0,
            "per_class_iou": {"car": [0, 10, 0, 20, 0, 30], "bus": [100.0] * 6},
            "class_present": {"car": [True, present[0], True, present[1], True, present[2]], "bus": [False] * 6}}


def test_report_tables_from_hand_made_reports():
    fc = [_forecast("tensformer:cpu", "predicted", 20.0), _forecast("ego-warp-gt", "ground-truth", 30.0,
                                                                    present=(True, False, True))]
    assert method_label(fc[0]) == "OccTENS world model (cpu)"
    assert method_label(fc[1]) == "ego-warp-gt (GT poses)"
    rows = forecast_rows(fc)
    assert list(rows[0])[:6] == ["method", "poses", "mIoU 1s", "mIoU 2s", "mIoU 3s", "mIoU avg"]
    assert rows[1]["mIoU 3s"] == 28.0 and rows[1]["IoU avg"] == 40.0
    pc = {r["class"]: r for r in per_class_rows(fc)}
    assert pc["car"]["OccTENS world model (cpu)"] == pytest.approx(20.0)  # mean of 10, 20, 30
    assert pc["car"]["ego-warp-gt (GT poses)"] == pytest.approx(20.0)  # 2 s has no GT car: mean of 10, 30
    assert pc["bus"]["OccTENS world model (cpu)"] == "absent"  # never in the GT: not the occworld rule's 100

    ctl = {"predictor": "tensformer:cpu", "poses": "commanded",
           "commands": {"gt": {"static_miou_mean": 80.0, "traj_l2": [0.1, 0.4]},
                        "turn-left": {"static_miou_mean": 60.0, "traj_l2": [0.2, 0.6]}}}
    row = control_rows([ctl])[0]
    assert row["gt"] == 80.0 and row["turn-left"] == 60.0 and row["trajectory L2 at 3 s (m)"] == pytest.approx(0.5)

    rec = recon_row({"num_frames": 4, "miou": 37.6, "miou_present": 18.4, "iou": 47.3,
                     "codebook_usage": {"usage": [0.0005, 0.34], "perplexity": [1.75, 1089.9]}})
    assert rec["codebook usage per scale (%)"] == pytest.approx([0.05, 34.0])
    assert rec["perplexity per scale"] == [2, 1090]


def test_from_scratch_says_how_long_from_the_recipes(capsys):
    """--from-scratch announces the recipes' own caps: configs/cpu_long.yaml (155 min) + preset cpu's world (175 min)."""
    from occtens.demo import DemoSettings, training_minutes

    assert training_minutes(DemoSettings(from_scratch=True)) == (155.0, 175.0)
    s = DemoSettings(from_scratch=True)
    assert s.trains and "--config" in s.tokenizer_args() and s.world_args() == ["--preset", "cpu"]
    assert DemoSettings(quick=True).synth_args()[:2] == ["--train-scenes", "2"]
    assert DemoSettings().synth_args() == ["--seed", "0"]  # the synth defaults: 40 + 4 scenes of 40 frames
