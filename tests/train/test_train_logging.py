"""Metric windows reduce as sums / counts; the CSV log survives a resume without duplicate steps."""

from __future__ import annotations

import csv

import pytest
import torch

from occtens.train.logging import CsvLog, MetricWindow


def test_window_weights_by_count_not_mean_of_means():
    w = MetricWindow()
    # step 1: 3 voxels correct of 4; step 2: 1 of 6 -> 4 / 10, not mean(0.75, 0.1667)
    w.add({"acc": (torch.tensor(3.0), 4), "loss": torch.tensor(2.0)}, default_count=2)
    w.add({"acc": (torch.tensor(1.0), 6), "loss": 4.0}, default_count=6)
    out = w.reduce(torch.device("cpu"))
    assert out["acc"] == pytest.approx(0.4)
    assert out["loss"] == pytest.approx((2 * 2 + 4 * 6) / 8)  # scalars weighted by the batch
    assert w.reduce(torch.device("cpu")) == {}  # reduce cleared the window


def test_window_state_round_trip():
    w = MetricWindow()
    w.add({"a": (torch.tensor(1.0), 2)}, default_count=1)
    w2 = MetricWindow()
    w2.load_state_dict(w.state_dict(), torch.device("cpu"))
    assert w2.reduce(torch.device("cpu")) == {"a": 0.5}


def test_window_refuses_non_scalar():
    with pytest.raises(ValueError, match="shape"):
        MetricWindow().add({"a": torch.zeros(3)}, default_count=1)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_csv_new_columns_and_resume_drops_later_rows(tmp_path):
    p = tmp_path / "metrics.csv"
    log = CsvLog(p)
    for s in (1, 2, 3, 4):
        log.log(s, "train", {"loss": 1.0 / s})
    log.log(4, "val", {"miou": 50.0})  # a new column: header grows, old rows keep blanks
    log.log(5, "train", {"loss": 0.2})
    rows = _rows(p)
    assert [r["step"] for r in rows] == ["1", "2", "3", "4", "4", "5"]
    assert rows[0]["miou"] == "" and rows[4]["miou"] == "50.0"
    with pytest.raises(ValueError, match="already exists"):
        CsvLog(p)
    # the run resumes from its step-3 checkpoint: rows after step 3 were logged by the lost steps
    log2 = CsvLog(p, resume_step=3)
    log2.log(4, "train", {"loss": 0.25})
    rows = _rows(p)
    assert [(r["step"], r["split"]) for r in rows] == [("1", "train"), ("2", "train"), ("3", "train"), ("4", "train")]
    assert float(rows[-1]["loss"]) == 0.25
