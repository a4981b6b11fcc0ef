"""`occtens eval recon` on the two vendored real Occ3D-nuScenes frames, through the command path
docs/datasets.md shows ("The shipped tokenizer on real frames"): scripts/real_fixture_index.py lays
them out as an Occ3D folder, `occtens index --source occ3d` indexes it, `occtens eval recon` scores a
tokenizer on it. A tiny randomly initialised tokenizer on the full 200 x 200 x 16 grid keeps it
fast; the report's structure and its class presence are checked against the label files, read
here with numpy alone. The shipped tokenizer's figures are not asserted (they are the doc's).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from occtens.cli import main
from occtens.grid import OCC3D_NUSCENES
from occtens.tokenizer import SceneTokenizer, save_tokenizer
from occtens.tokenizer.config import TokenizerConfig

REPO = Path(__file__).resolve().parents[2]
FILES = ("occ3d_frame_a_labels.npz", "occ3d_frame_b_labels.npz")
NAMES = OCC3D_NUSCENES.class_names
FREE = OCC3D_NUSCENES.free_index
SCORED = [c for c in range(OCC3D_NUSCENES.num_classes) if c != FREE]


def _script():
    spec = importlib.util.spec_from_file_location("real_fixture_index", REPO / "scripts" / "real_fixture_index.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _labels(fixtures: Path) -> tuple[np.ndarray, np.ndarray]:
    """(semantics, mask_camera) of the two frames, stacked (2, 200, 200, 16), straight from the npz files."""
    sem, cam = [], []
    for name in FILES:
        with np.load(fixtures / name) as z:
            sem.append(z["semantics"].astype(np.int64))
            cam.append(z["mask_camera"].astype(bool))
    return np.stack(sem), np.stack(cam)


def _iou(pred: np.ndarray, gt: np.ndarray) -> tuple[dict[str, float], float]:
    """Per-class IoU (percent, absent class -> None) and occupied-vs-free IoU, by plain counting."""
    per = {}
    for c in SCORED:
        g, p = gt == c, pred == c
        per[NAMES[c]] = None if not g.any() else 100.0 * (g & p).sum() / (g | p).sum()
    og, op = gt != FREE, pred != FREE
    return per, 100.0 * (og & op).sum() / (og | op).sum()


@pytest.fixture(scope="module")
def real(nuscenes_fixtures, tmp_path_factory):
    """(tmp folder, index JSON, tiny tokenizer folder, the model) for the two real frames."""
    tmp = tmp_path_factory.mktemp("real_recon")
    index = tmp / "real.json"
    assert _script().main(["--out", str(tmp / "real"), "--fixtures", str(nuscenes_fixtures),
                           "--index", str(index)]) == 0
    cfg = TokenizerConfig(grid="occ3d-nuscenes", embed_dim=2, channels=(8, 8), patch=4, downsample=8, head_dim=4,
                          out_hidden=0, code_dim=8, codebook_size=16, scales=(1, 5, 25), stem_kernel=1,
                          free_prior=None)  # no free-heavy head bias: the random model predicts many classes
    torch.manual_seed(0)
    model = SceneTokenizer(cfg).eval()
    save_tokenizer(tmp / "tok", model)
    return tmp, index, tmp / "tok", model


def test_the_layout_holds_the_two_fixture_files_as_one_val_split(real, nuscenes_fixtures):
    tmp, index, _, _ = real
    d = json.loads(index.read_text())
    assert d["splits"] == {"val": ["real-frame-a", "real-frame-b"]}
    frames = [f for s in d["scenes"] for f in s["frames"]]
    assert len(frames) == 2
    for f, name in zip(frames, FILES):
        assert (Path(d["root"]) / f["label_path"]).read_bytes() == (nuscenes_fixtures / name).read_bytes()
    # a second run over its own output is allowed, a foreign folder is not
    script = _script()
    script.build(tmp / "real", nuscenes_fixtures)
    (tmp / "other").mkdir()
    (tmp / "other" / "x.txt").write_text("x")
    with pytest.raises(SystemExit, match="not an earlier output"):
        script.build(tmp / "other", nuscenes_fixtures)


@pytest.mark.parametrize("camera_mask", [False, True], ids=["all-voxels", "camera-mask"])
def test_recon_report_on_the_real_frames(real, nuscenes_fixtures, camera_mask, capsys):
    tmp, index, tok, model = real
    out = tmp / f"recon_{camera_mask}.json"
    args = ["eval", "recon", "--checkpoint", str(tok), "--data", str(index), "--out", str(out), "--no-progress"]
    assert main(args + (["--camera-mask"] if camera_mask else [])) == 0
    printed = capsys.readouterr().out
    rep = json.loads(out.read_text())

    sem, cam = _labels(nuscenes_fixtures)
    sel = cam if camera_mask else np.ones_like(cam)
    counts = np.bincount(sem[sel], minlength=len(NAMES))
    present = [NAMES[c] for c in SCORED if counts[c] > 0]
    absent = [NAMES[c] for c in SCORED if counts[c] == 0]
    # the two frames hold 13 of the 17 classes (the same 13 inside the camera mask)
    assert len(present) == 13 and absent == ["pedestrian", "traffic_cone", "trailer", "truck"]

    assert (rep["num_frames"], rep["split"], rep["camera_mask"]) == (2, "val", camera_mask)
    assert rep["voxels"] == int(sel.sum())
    assert rep["classes_present"] == present and rep["classes_absent"] == absent
    assert rep["class_present"] == {NAMES[c]: bool(counts[c]) for c in SCORED}
    assert rep["gt_voxels"] == {NAMES[c]: int(counts[c]) for c in SCORED}
    assert f"classes present ({len(present)}/17); absent, left out of the present-class mIoU: {', '.join(absent)}" \
        in printed

    # the figures recomputed from the model's own reconstruction, counted with numpy
    with torch.no_grad():
        pred = model.decode_labels(model.indices_to_fhat(model.encode(torch.from_numpy(sem)))).numpy()
    per, iou = _iou(pred[sel], sem[sel])
    assert iou > 0 and (pred[sel][..., None] == [NAMES.index(n) for n in absent]).any()  # not a vacuous check
    assert rep["iou"] == pytest.approx(iou)
    for name in present:
        assert rep["per_class_iou"][name] == pytest.approx(per[name])
    assert all(rep["per_class_iou"][name] == 100.0 for name in absent)  # the metric's convention
    assert rep["miou_present"] == pytest.approx(np.mean([per[n] for n in present]))
    assert rep["miou"] == pytest.approx(np.mean([rep["per_class_iou"][NAMES[c]] for c in SCORED]))
    assert rep["absent_class_fp"] == {NAMES[c]: int((pred[sel] == c).sum()) if counts[c] == 0 else 0
                                      for c in SCORED}
    assert rep["pred_voxels"] == {NAMES[c]: int((pred[sel] == c).sum()) for c in SCORED}
    cu = rep["codebook_usage"]
    assert len(cu["usage"]) == len(model.cfg.scales) and cu["codebook_size"] == 16


def test_the_readme_real_frame_line_is_what_the_shipped_tokenizer_gives(real, capsys):
    """docs/results/headline/real/recon.json (the README's real-frame line) re-measured with the
    shipped tokenizer: a new tokenizer in weights/cpu without a new report fails here."""
    committed = json.loads((REPO / "docs" / "results" / "headline" / "real" / "recon.json").read_text())
    assert committed["checkpoint"] == "weights/cpu/tokenizer" and committed["camera_mask"] is False
    tmp, index, _, _ = real
    out = tmp / "shipped.json"
    assert main(["eval", "recon", "--checkpoint", str(REPO / "weights" / "cpu" / "tokenizer"), "--data", str(index),
                 "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    rep = json.loads(out.read_text())
    assert rep["classes_present"] == committed["classes_present"]
    for key in ("miou_present", "iou"):
        assert rep[key] == pytest.approx(committed[key], abs=0.05), key
    for name in rep["classes_present"]:
        assert rep["per_class_iou"][name] == pytest.approx(committed["per_class_iou"][name], abs=0.05), name
