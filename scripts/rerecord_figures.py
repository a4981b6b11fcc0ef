"""Measure a shipped-weights folder's figure sets again with the current code and record them.

    python scripts/rerecord_figures.py --weights weights/cpu --data INDEX --why "..."

For a change of the *code* that moves the figures of unchanged weights (a fix of the generation
loop, say): every figure set of ``MANIFEST.json`` is measured again on its recorded windows and
frames (``occtens.shipped.evaluate_figures``, what ``tests/shipped/test_shipped_figures.py`` re-measures),
its forecasting and planning figures are replaced, the old ones kept under ``"previous"`` with
``--why``, and the manifest is rewritten atomically. The weights, their checksums and the
reconstruction figures stay as they are (a changed recon figure means changed weights or
tokenizer code: then re-export instead). ``INDEX`` must index the manifest's synthetic val set
(``occtens synth`` with the manifest's ``data.synth_args``, then ``occtens index``).

``--data-changed``: for a change of the *synthetic world* (``occtens synth`` writes other val scenes
for the same command): the reconstruction figures are measured again and replaced too, and
``data.verified`` says the figures are of the new world (the weights were trained on the old one).
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from occtens.data.index import SceneIndex
from occtens.io import atomic_write_json, read_json
from occtens.shipped import MANIFEST_FILE, compare_figures, evaluate_figures, verify_shipped


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="weights/cpu", help="the shipped-weights folder")
    ap.add_argument("--data", required=True, help="scene index of the manifest's val set")
    ap.add_argument("--why", required=True, help="the code change that moved the figures (recorded)")
    ap.add_argument("--data-changed", action="store_true",
                    help="the synthetic world changed: replace the reconstruction figures too")
    args = ap.parse_args(argv)
    folder = Path(args.weights)
    verify_shipped(folder)  # every file's size and SHA-256 first
    path = folder / MANIFEST_FILE
    manifest = read_json(path, "shipped-weights manifest", ValueError)
    index = SceneIndex.load(args.data)
    for fig in manifest["figures"]:
        spec = lambda s: None if s == "all" else s  # noqa: E731
        measured = evaluate_figures(folder, index, fig["split"], windows=spec(fig["windows"]), frames=spec(fig["frames"]))
        if measured["num_windows"] != fig["num_windows"] or measured["num_frames"] != fig["num_frames"]:
            raise SystemExit(f"{args.data}: the recorded windows / frames of a figure set are not all in this index")
        recon_drift = compare_figures({"recon": fig["recon"]}, {"recon": measured["recon"]},
                                      {"recon": manifest["tolerance"]["recon"]})
        if recon_drift and not args.data_changed:
            raise SystemExit("the reconstruction figures moved, so the weights or the tokenizer code did: "
                             "re-export the weights instead\n" + "\n".join(recon_drift))
        for line in compare_figures(fig, measured, manifest["tolerance"]) or ["every figure within tolerance"]:
            print(f"{fig['num_windows']} windows: {line}")
        replaced = ("recon", "forecast", "planning", "seconds") if args.data_changed else ("forecast", "planning", "seconds")
        fig["previous"] = {**{k: fig[k] for k in replaced}, "replaced": datetime.date.today().isoformat(), "why": args.why}
        fig.update({k: measured[k] for k in replaced})
    if args.data_changed:
        data = manifest["data"]
        data["previous_verified"] = data.get("verified")
        data["verified"] = (f"figures measured again on {datetime.date.today().isoformat()} on the val set this code's "
                            f"`{data.get('synth_command') or 'occtens synth'}` writes ({args.why}); the weights were "
                            "trained on the world before that change")
    atomic_write_json(path, manifest)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
