"""The README's Python example runs exactly as written (on a tiny trained run, exported as shipped weights)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.shipped import WEIGHTS_ENV

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_example_runs(tiny_runs, tiny_world_run, tmp_path, monkeypatch, capsys):
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    example = next(b for b in blocks if "load_predictor" in b)
    index, tok = tiny_runs
    # the tiny run as shipped weights "cpu"; the fixtures train in-process, so their run.json
    # records pytest's argv and the commands are given
    common = f"--preset tiny --data {index} --no-progress --no-tensorboard"
    assert main(["export-weights", "--world", str(tiny_world_run), "--out", str(tmp_path / "cpu"), "--data", str(index),
                 "--eval-windows", "1", "--no-progress", "--tokenizer-command", f"occtens train tokenizer {common} --out {tok}",
                 "--world-command", f"occtens train world {common} --tokenizer {tok} --out {tiny_world_run}"]) == 0
    monkeypatch.setenv(WEIGHTS_ENV, str(tmp_path))
    scene = SceneIndex.load(index).splits["val"][0]
    env = {"INDEX": str(index), "SCENE": scene}
    capsys.readouterr()
    exec(compile(example, str(README), "exec"), env)  # noqa: S102 - the README's own code
    assert env["run"] == tmp_path / "cpu"
    assert env["fc"]["pred"].shape == (2, 32, 32, 4) and env["fc"]["pred"].dtype == np.uint8
    assert env["turn"]["traj"].shape == (2, 2)
    fc, pl = env["reports"]["forecast"], env["reports"]["planning"]
    assert fc["num_windows"] == pl["num_windows"] == 4 and len(fc["windows"]) == 4
    assert len(fc["miou"]) == len(pl["l2_at"]) == 2  # the tiny model's 2 future steps
    out = capsys.readouterr().out
    assert "(2, 32, 32, 4)" in out and str(fc["miou"]) in out
