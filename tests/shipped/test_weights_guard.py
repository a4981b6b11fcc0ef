"""Every weights load checks what it loads.

Broken weights whose checksums were recomputed (a NaN in one world-model tensor), a shipped
folder whose MANIFEST.json no longer matches its files, and weights of another width are refused
by the CLI (``forecast``, ``eval --predictor``, ``eval recon --checkpoint``) and by the Python
loaders alike, each in one line naming the file; ``load_shipped`` takes only folder names inside
its weights folder. The tiny runs come from tests/world/conftest.py, the manifest case uses a
copy of the real shipped ``weights/cpu``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from occtens.cli import main
from occtens.data.index import SceneIndex
from occtens.pretrained import CheckpointError, ShippedWeightsError, load_pretrained_config, state_mismatch
from occtens.shipped import MANIFEST_FILE, load_shipped
from occtens.tokenizer.scene import load_tokenizer
from occtens.world import load_predictor
from occtens.world.config import WorldConfig
from occtens.world.model import TENSFormer
from occtens.world.predictor import load_world

_spec = importlib.util.spec_from_file_location("world_fixtures", Path(__file__).parents[1] / "world" / "conftest.py")
_world_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_world_fixtures)
tiny_runs = _world_fixtures.tiny_runs
tiny_world_run = _world_fixtures.tiny_world_run

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "weights" / "cpu"


# ---------------------------------------------------------------------------------------- helpers
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _revouch(run: Path) -> None:
    """Rewrite run/config.json so that it vouches for the current model.safetensors: the weights'
    SHA-256 and size, and the config checksum (SHA-256 of the compact, key-sorted JSON of kind,
    config and weights), as someone who recomputes every checksum after editing the weights would."""
    meta = json.loads((run / "config.json").read_text())
    blob = (run / meta["weights"]["file"]).read_bytes()
    meta["weights"] = {**meta["weights"], "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)}
    vouched = {k: meta[k] for k in ("kind", "config", "weights")}
    meta["checksum"] = hashlib.sha256(json.dumps(vouched, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    (run / "config.json").write_text(json.dumps(meta))


def _poison(run: Path, prefix: str) -> str:
    """Set one element of the first tensor whose name starts with ``prefix`` to NaN, re-vouched; returns its name."""
    path = run / "model.safetensors"
    state = load_file(str(path))
    key = sorted(k for k in state if k.startswith(prefix) and state[k].is_floating_point())[0]
    state[key].view(-1)[0] = float("nan")
    save_file(state, str(path))
    _revouch(run)
    return key


def _tree(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder``: proof that a refusal wrote nothing."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _refused(argv: list[str], capsys) -> str:
    """Run the CLI, expect exit 1, return its one error line."""
    capsys.readouterr()
    assert main(argv) == 1, argv
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err[:2000]
    return err


def _cli_loads(run: Path, index: Path, out: Path) -> list[list[str]]:
    """The CLI commands that load the world model of ``run``."""
    scene = SceneIndex.load(index).splits["val"][0]
    return [["forecast", "--checkpoint", str(run), "--data", str(index), "--scene", scene, "--out", str(out / "fc")],
            ["eval", "forecast", "--predictor", str(run), "--data", str(index), "--out", str(out / "rep.json"),
             "--no-progress"]]


# ---------------------------------------------------------------------------------------- NaN weights
def test_a_nan_in_the_temporal_stack_is_refused_everywhere(tiny_world_run, tiny_runs, tmp_path, capsys):
    index, _ = tiny_runs
    grid = SceneIndex.load(index).grid
    run = _copy(tiny_world_run, tmp_path / "nan_run")
    key = _poison(run, "temporal.")
    # every checksum agrees with the poisoned file: only the finiteness check can catch it
    want = rf"{run / 'model.safetensors'}: parameter {key} holds 1 non-finite value"
    with pytest.raises(CheckpointError, match=want.replace(".", r"\.")):
        load_predictor(run, grid)
    out = tmp_path / "out"
    out.mkdir()
    before = _tree(tmp_path)
    for argv in _cli_loads(run, index, out):
        err = _refused(argv, capsys)
        assert f"{run / 'model.safetensors'}: parameter {key} holds 1 non-finite value" in err, err
    assert _tree(tmp_path) == before  # no forecast folder, no report

    # the run as trained forecasts (the refusal is the NaN's, not the copying's)
    assert main(_cli_loads(tiny_world_run, index, tmp_path / "ok")[0]) == 0


def test_a_nan_in_a_tokenizer_is_refused_by_eval_recon_and_load_tokenizer(tiny_runs, tmp_path, capsys):
    index, tok = tiny_runs
    run = _copy(tok, tmp_path / "nan_tok")
    key = _poison(run, "")
    with pytest.raises(CheckpointError, match=rf"model\.safetensors: (parameter|buffer) {key.replace('.', r'[.]')} "
                                              "holds 1 non-finite"):
        load_tokenizer(run)
    err = _refused(["eval", "recon", "--checkpoint", str(run), "--data", str(index), "--out",
                    str(tmp_path / "recon.json"), "--no-progress"], capsys)
    assert f"{run / 'model.safetensors'}: " in err and key in err and "non-finite" in err
    assert not (tmp_path / "recon.json").exists()


# ---------------------------------------------------------------------------------------- MANIFEST.json
@pytest.fixture(scope="module")
def shipped_copy(tmp_path_factory) -> Path:
    """A copy of the real shipped weights (about 22 MB) as ROOT/cpu."""
    if not (SHIPPED / MANIFEST_FILE).is_file():
        pytest.skip(f"no shipped weights at {SHIPPED}")
    root = tmp_path_factory.mktemp("shipped_root")
    _copy(SHIPPED, root / "cpu")
    return root / "cpu"


def test_a_manifest_with_zeroed_checksums_is_refused_by_cli_and_python(shipped_copy, tiny_runs, tmp_path, capsys):
    index, _ = tiny_runs
    load_world(shipped_copy)  # the copy as shipped loads
    bad = _copy(shipped_copy, tmp_path / "cpu")
    man = json.loads((bad / MANIFEST_FILE).read_text())
    for rec in man["files"].values():
        rec["sha256"] = "0" * 64
    (bad / MANIFEST_FILE).write_text(json.dumps(man))
    want = rf"{bad / 'config.json'}: SHA-256 [0-9a-f]{{12}}\.\.\., {bad / MANIFEST_FILE} records 000000000000\.\.\."
    with pytest.raises(ShippedWeightsError, match=want):
        load_shipped("cpu", root=tmp_path)
    with pytest.raises(ShippedWeightsError, match=want):  # the run-folder loaders read the manifest too
        load_predictor(bad, SceneIndex.load(index).grid)
    with pytest.raises(ShippedWeightsError, match=want):  # and so does the tokenizer inside the folder
        load_tokenizer(bad / "tokenizer")
    out = tmp_path / "out"
    out.mkdir()
    for argv in [*_cli_loads(bad, index, out),
                 ["eval", "recon", "--checkpoint", str(bad / "tokenizer"), "--data", str(index), "--out",
                  str(out / "recon.json"), "--no-progress"]]:
        err = _refused(argv, capsys)
        assert f"{bad / 'config.json'}: SHA-256 " in err and f"{bad / MANIFEST_FILE} records 000000000000" in err, err
    assert sorted(out.iterdir()) == []


# ---------------------------------------------------------------------------------------- shapes
def test_weights_of_another_width_are_one_short_line(tiny_world_run, tiny_runs, tmp_path, capsys):
    index, _ = tiny_runs
    run = _copy(tiny_world_run, tmp_path / "wide")
    cfg = load_pretrained_config(run, WorldConfig)
    torch.manual_seed(0)
    wide = TENSFormer(dataclasses.replace(cfg, width=2 * cfg.width))
    state = {k: v.detach().clone().contiguous() for k, v in wide.state_dict().items()}
    save_file(state, str(run / "model.safetensors"))
    _revouch(run)  # config.json vouches for the file, but its config has the old width
    with pytest.raises(CheckpointError) as e:
        load_predictor(run, SceneIndex.load(index).grid)
    msg = str(e.value)
    assert len(msg) < 500 and "\n" not in msg, msg[:2000]
    assert msg.startswith(f"{run / 'model.safetensors'}: weights do not fit the model"), msg
    assert "of another shape (e.g. " in msg and f"{2 * cfg.width}" in msg and "missing" not in msg, msg
    for argv in _cli_loads(run, index, tmp_path / "out"):
        err = _refused(argv, capsys)
        assert len(err) < 500 and "of another shape" in err and str(run / "model.safetensors") in err, err[:2000]


def test_the_mismatch_line_counts_and_shows_shapes():
    """state_mismatch on a hand-made case: exact counts and the first keys with their shapes."""
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.Linear(3, 2))
    state = {"0.weight": torch.zeros(5, 4), "0.bias": torch.zeros(5), "1.weight": torch.zeros(2, 3),
             "extra": torch.zeros(1)}
    assert state_mismatch(state, model) == (
        "2 of another shape (e.g. 0.weight: file (5, 4), model (3, 4); 0.bias: file (5,), model (3,)); "
        "1 missing from the file (e.g. 1.bias (2,)); 1 unexpected (e.g. extra (1,))")
    assert state_mismatch(model.state_dict(), model) is None


# ---------------------------------------------------------------------------------------- load_shipped
def test_load_shipped_takes_only_names_inside_its_folder(shipped_copy, tmp_path):
    root = tmp_path / "weights"
    root.mkdir()
    outside = _copy(shipped_copy, tmp_path / "x")  # a valid shipped folder beside root, not in it
    for name in ("../x", str(outside), "a/b", "", ".", ".."):
        with pytest.raises(ShippedWeightsError, match=r"not the name of a folder in"):
            load_shipped(name, root=root)
    (root / "link").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ShippedWeightsError, match=r"link: links to .*, outside"):
        load_shipped("link", root=root)
    # a name inside it loads
    _copy(outside, root / "cpu")
    assert load_shipped("cpu", root=root) == root / "cpu"
