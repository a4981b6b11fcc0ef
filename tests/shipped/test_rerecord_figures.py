"""scripts/rerecord_figures.py: figures of unchanged weights measured again and recorded, the old
ones kept; a moved reconstruction figure is refused unless the synthetic world changed. Slow: the
module builds its own tiny export (about 90 s on two cores)."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from occtens.shipped import MANIFEST_FILE, verify_shipped

from .test_shipped import tiny_export, tiny_runs, tiny_world_run  # noqa: F401  (module-scoped fixtures)

_spec = importlib.util.spec_from_file_location("rerecord_figures", Path(__file__).parents[2] / "scripts" / "rerecord_figures.py")
rerecord = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rerecord)


def _tampered(tiny_export, tmp_path, recon_delta: float) -> tuple[Path, dict]:  # noqa: F811
    folder = tmp_path / "tiny"
    shutil.copytree(tiny_export[1], folder)
    path = folder / MANIFEST_FILE
    m = json.loads(path.read_text())
    true = json.loads(json.dumps(m["figures"][0]))
    m["figures"][0]["forecast"]["miou_1s"] += 5.0  # as if measured on another world
    m["figures"][0]["recon"]["miou"] += recon_delta
    path.write_text(json.dumps(m))
    return folder, true


@pytest.mark.slow
def test_forecast_figures_are_replaced_and_the_old_ones_kept(tiny_export, tiny_runs, tmp_path):  # noqa: F811
    folder, true = _tampered(tiny_export, tmp_path, 0.0)
    assert rerecord.main(["--weights", str(folder), "--data", str(tiny_runs[0]), "--why", "a fix"]) == 0
    fig = verify_shipped(folder)["figures"][0]
    assert fig["forecast"] == true["forecast"]  # measured again: the untampered figures
    assert fig["previous"]["forecast"]["miou_1s"] == pytest.approx(true["forecast"]["miou_1s"] + 5.0)
    assert fig["previous"]["why"] == "a fix" and "recon" not in fig["previous"]


@pytest.mark.slow
def test_a_moved_reconstruction_needs_data_changed(tiny_export, tiny_runs, tmp_path):  # noqa: F811
    folder, true = _tampered(tiny_export, tmp_path, 5.0)
    args = ["--weights", str(folder), "--data", str(tiny_runs[0]), "--why", "the world changed"]
    with pytest.raises(SystemExit, match="reconstruction figures moved"):
        rerecord.main(args)
    assert rerecord.main(args + ["--data-changed"]) == 0
    m = verify_shipped(folder)
    fig = m["figures"][0]
    assert fig["recon"] == true["recon"] and fig["forecast"] == true["forecast"]
    assert fig["previous"]["recon"]["miou"] == pytest.approx(true["recon"]["miou"] + 5.0)
    assert "the world changed" in m["data"]["verified"] and "previous_verified" in m["data"]
