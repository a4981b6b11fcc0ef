"""The time-order check that the Occ3D and OccWorld readers share (occtens.data.readers.common)."""

from __future__ import annotations

import numpy as np

from occtens.data.index import Frame
from occtens.data.readers.common import time_order_problems


def _frames(*stamps: int) -> list[Frame]:
    return [Frame(token=f"t{i}", timestamp=ts, label_path=f"gts/s/t{i}/labels.npz", ego2global=np.eye(4))
            for i, ts in enumerate(stamps)]


def test_time_order_problems_in_order_is_clean():
    assert time_order_problems(_frames(0, 500_000, 1_000_000), "f.json: scene s", "is listed after") == []
    assert time_order_problems([], "f.json: scene s", "is listed after") == []


def test_time_order_problems_messages():
    probs = time_order_problems(_frames(0, 0, 1000, 500), "ann.json: scene s1", "is listed after")
    assert probs == [
        "ann.json: scene s1: duplicated timestamp 0 (tokens t0, t1)",
        "ann.json: scene s1: frames out of time order (token t3 at 500 is listed after t2 at 1000)",
    ]
    # the OccWorld reader's wording
    assert time_order_problems(_frames(10, 5), "x.pkl: scene a", "comes after") == [
        "x.pkl: scene a: frames out of time order (token t1 at 5 comes after t0 at 10)"
    ]
