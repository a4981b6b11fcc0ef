"""The README's Python example runs exactly as written (on a tiny trained run)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from occtens.data.index import SceneIndex

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_example_runs(tiny_runs, tiny_world_run, capsys):
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    example = next(b for b in blocks if "load_predictor" in b)
    index, _ = tiny_runs
    scene = SceneIndex.load(index).splits["val"][0]
    env = {"RUN": str(tiny_world_run), "INDEX": str(index), "SCENE": scene}
    exec(compile(example, str(README), "exec"), env)  # noqa: S102 - the README's own code
    assert env["fc"]["pred"].shape == (2, 32, 32, 4) and env["fc"]["pred"].dtype == np.uint8
    assert env["turn"]["traj"].shape == (2, 2)
    assert "(2, 32, 32, 4)" in capsys.readouterr().out
