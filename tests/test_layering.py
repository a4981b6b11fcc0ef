"""The package's layers are strict: importing an area (every module of it, in a fresh interpreter)
loads only the areas below it.

    grid, config, io, distributed, pretrained, precision   (bottom)
    data            on the bottom
    tokenizer       on data
    world           on tokenizer and data
    train, eval     on world, tokenizer, data (train may use eval's metric accumulators; eval never train)
    viz             on data
    command-line modules (*/cli.py, occtens.cli, bench, demo) on top of everything

The presets load the configs only: ``occtens.train.config`` without the trainer.
"""

from __future__ import annotations

import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import occtens

REPO = Path(__file__).resolve().parents[1]
AREAS = ("data", "tokenizer", "world", "train", "eval", "viz")
CLI_MODULES = {"cli", "bench", "demo"}
FORBIDDEN = {
    "data": {"tokenizer", "world", "train", "eval", "viz", "presets"},
    "tokenizer": {"world", "train", "eval", "viz", "presets"},
    "world": {"train", "eval", "viz", "presets"},
    "train": {"viz"},
    "eval": {"train", "viz"},
    "viz": {"tokenizer", "world", "train", "eval", "presets"},
}


def _library_modules(area: str) -> list[str]:
    pkg = Path(occtens.__file__).parent / area
    out = [f"occtens.{area}"]
    for m in pkgutil.walk_packages([str(pkg)], prefix=f"occtens.{area}."):
        if m.name.rsplit(".", 1)[-1] not in CLI_MODULES:
            out.append(m.name)
    return out


def _loaded_after_import(modules: list[str]) -> list[str]:
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(n for n in sys.modules if n.startswith('occtens.'))))")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("area", AREAS)
def test_an_area_loads_only_the_areas_below_it(area):
    mods = _library_modules(area)
    loaded = _loaded_after_import(mods)
    areas = {n.split(".")[1] for n in loaded}
    bad = sorted(areas & FORBIDDEN[area])
    culprits = [n for n in loaded if n.split(".")[1] in FORBIDDEN[area]]
    assert not bad, f"importing occtens.{area} loaded {bad}: {culprits}"


def test_presets_load_configs_without_the_trainer():
    loaded = set(_loaded_after_import(["occtens.presets"]))
    assert "occtens.train.config" in loaded
    assert not {"occtens.train.trainer", "occtens.distributed"} & loaded
    assert not any(n.startswith(("occtens.eval", "occtens.viz")) for n in loaded)
