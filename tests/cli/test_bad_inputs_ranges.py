"""Inputs in range or refused, in the style of ``tests/cli/test_bad_inputs.py``.

Every case runs the ``occtens`` command line. A refusal exits 1 with one line on stderr and, with
``--debug``, raises exactly the expected exception with the expected message; an argparse refusal
exits 2; ``check-data`` lists the problem. Nothing outside the output folder changes: the test
folder (and the world-model run a forecast reads) is hashed before and after.

- commanded motions outside the motion tokenizer's range are refused with the range, or clipped
  on ``--clip-commands`` and recorded as clipped (forecast file meta, eval control report);
- finite but absurd poses and ego jumps are refused by every ``eval`` command, as ``check-data``
  lists them (one shared check);
- a scene listed in two splits is listed by ``check-data`` and refused by ``eval``;
- ``--step-seconds`` outside [0.001, 60] (inf, 1e-300, nan) and ``--steps`` beyond 10 x the
  model's context are refused; complex / string / boolean trajectories are refused by name;
- control characters in scene names reach the terminal escaped.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from occtens.cli import main
from occtens.data.forecast_file import load_forecast
from occtens.data.index import MAX_POSE_TRANSLATION, IndexError_, SceneIndex
from occtens.eval.loop import EvalConfig
from occtens.io import printable
from occtens.tokenizer.motion import MotionTokenizer

from .test_bad_inputs import Lists, Raises, Usage, Workspace, _snapshot, run_case
from ..world.conftest import tiny_runs, tiny_world_run  # noqa: F401 (fixtures)

EVAL_KINDS = ("forecast", "planning", "control", "longterm")


def _eval(ws: Workspace, kind: str, data: Path, *extra: str) -> list[str]:
    return ["eval", kind, "--data", str(data), "--predictor", "copy-last", "--no-progress",
            "--out", str(ws.out / "r.json"), *extra]


def _pose(d: dict, scene: int, frame: int) -> list[list[float]]:
    return d["scenes"][scene]["frames"][frame]["ego2global"]


def _far_pose(d: dict, every_frame: bool) -> None:
    """Translation x = 1e300 m: in frame 3 of s2 only, or in every frame (then no ego jump at all)."""
    for i, f in enumerate(d["scenes"][1]["frames"]):
        if every_frame or i == 3:
            f["ego2global"][0][3] = 1e300


def _jump(d: dict) -> None:
    """Frame 5 of s2 is 1 km away from frames 4 and 6 (a pose within every bound, an impossible step)."""
    _pose(d, 1, 5)[0][3] += 1000.0


def _both_splits(d: dict) -> None:
    d["splits"]["train"].append("s2")


def _check(ws: Workspace, edit: Callable[[dict], None], *extra: str) -> list[str]:
    return ws.check(ws.index(edit), *extra)


FAR = (r"s2 frame 3 \(s2-tok003\): ego2global translation \[1e\+300, -?[\d.]+, 0\] m is more than "
       + re.escape(f"{MAX_POSE_TRANSLATION:g} m from the origin"))
JUMP = r"s2 frame 5 \(s2-tok005\): ego jumps 100\d\.\d m in 0\.50 s \(> 70 m/s"
SPLITS = (r"1 scene\(s\) listed in more than one split \(a scene evaluated on what it was trained on\): "
          r"s2 in 'train' and 'val'")

CASES: dict[str, Callable[[Workspace], tuple[list[str], "Raises | Lists | Usage"]]] = {
    # ---- finding 7: finite but absurd poses, in every eval command and in check-data
    **{f"eval {k}: translation 1e300 in one frame": (
        lambda ws, k=k: (_eval(ws, k, ws.index(lambda d: _far_pose(d, False))), Raises(IndexError_, FAR)))
       for k in EVAL_KINDS},
    "eval forecast: translation 1e300 in every frame": lambda ws: (
        _eval(ws, "forecast", ws.index(lambda d: _far_pose(d, True))), Raises(IndexError_, FAR)),
    "check-data: translation 1e300 in every frame": lambda ws: (
        _check(ws, lambda d: _far_pose(d, True)), Lists(FAR, also=(r"s2 frame 11 .*translation \[1e\+300",))),
    **{f"eval {k}: a 1 km ego jump": (
        lambda ws, k=k: (_eval(ws, k, ws.index(_jump)), Raises(IndexError_, r"index\.json: 2 pose problem\(s\): .*"
                                                                              + JUMP)))
       for k in EVAL_KINDS},
    "check-data: a 1 km ego jump": lambda ws: (_check(ws, _jump), Lists(JUMP)),
    # ---- finding 8: a scene in two splits
    "check-data: scene in train and val": lambda ws: (_check(ws, _both_splits), Lists(SPLITS)),
    **{f"eval {k}: scene in train and val": (
        lambda ws, k=k: (_eval(ws, k, ws.index(_both_splits)), Raises(IndexError_, SPLITS)))
       for k in EVAL_KINDS},
    "eval forecast --split train: scene in train and val": lambda ws: (
        _eval(ws, "forecast", ws.index(_both_splits), "--split", "train"), Raises(IndexError_, SPLITS)),
    # ---- finding 9: --step-seconds
    **{f"eval {k} --step-seconds {v}": (
        lambda ws, k=k, v=v, want=want: (_eval(ws, k, ws.index(), "--step-seconds", v),
                              Usage(rf"--step-seconds: {re.escape(want)} must be a finite number within "
                                    r"\[0\.001, 60\] s")))
       for k in ("forecast", "planning") for v, want in (("inf", "inf"), ("1e-300", "1e-300"), ("nan", "nan"),
                                                         ("-0.5", "-0.5"), ("61", "61"), ("0", "0"))},
    "eval --step-seconds abc": lambda ws: (_eval(ws, "forecast", ws.index(), "--step-seconds", "abc"),
                                           Usage(r"--step-seconds: 'abc' is not a number")),
}


def _run_case(argv: list[str], expect, ws: Workspace, capsys, extra_roots: tuple[Path, ...] = ()) -> None:
    """The checks of tests/cli/test_bad_inputs.py: exit code, one line, exact exception, nothing changed."""
    run_case(argv, expect, ws, capsys, roots=(ws.base, *extra_roots))


@pytest.mark.parametrize("name", list(CASES))
def test_bad_range(name, tmp_path, monkeypatch, capsys):
    ws = Workspace(tmp_path)
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    argv, expect = CASES[name](ws)
    _run_case(argv, expect, ws, capsys)


def test_step_seconds_bounds_in_the_python_api():
    for bad in (float("inf"), float("nan"), 1e-300, 0.0, 61.0):
        with pytest.raises(ValueError, match=r"step_seconds must be a finite number of seconds within \[0\.001, 60\]"):
            EvalConfig(step_seconds=bad).validate()
    EvalConfig(step_seconds=0.001).validate()
    EvalConfig(step_seconds=60.0).validate()


def test_readers_and_generators_never_list_a_scene_twice(tmp_path):
    """The fixtures and the synthetic generator give disjoint splits (else every eval would now refuse them)."""
    from occtens.data.readers import read_occ3d
    from occtens.data.synthetic.config import SynthConfig
    from occtens.data.synthetic.generate import generate_dataset

    ws = Workspace(tmp_path)
    assert not SceneIndex.from_dict(read_occ3d(ws.layout()).to_dict()).problems()
    generate_dataset(tmp_path / "synth", SynthConfig(train_scenes=2, val_scenes=1, frames=2, style="clean"),
                     progress=False)
    idx = read_occ3d(tmp_path / "synth")
    assert set(idx.splits["train"]).isdisjoint(idx.splits["val"]) and not idx.problems()


# ------------------------------------------------------------------ the world-model cases (finding 6, 9)
class World:
    """A workspace whose in/ holds a copy of the tiny index and the trajectory files of a case."""

    def __init__(self, ws: Workspace, index: Path, run: Path) -> None:
        self.ws, self.run = ws, run
        self.index = ws.inp / "index.json"
        self.index.write_text(Path(index).read_text())
        self.scene = SceneIndex.load(self.index).splits["val"][0]
        self.motion = MotionTokenizer.load(run / "motion_tokenizer.json")

    def traj(self, rows, name: str = "traj.json") -> Path:
        p = self.ws.inp / name
        if name.endswith(".npy"):
            np.save(p, rows)
        else:
            p.write_text(json.dumps({"motion": rows}))
        return p

    def forecast(self, *extra: str, steps: int = 3) -> list[str]:
        return ["forecast", "--checkpoint", str(self.run), "--data", str(self.index), "--scene", self.scene,
                "--steps", str(steps), "--out", str(self.ws.out / "fc"), *extra]

    def rng(self, c: int) -> str:
        return rf"\[{re.escape(f'{self.motion.range_min[c]:.3g}')}, {re.escape(f'{self.motion.range_max[c]:.3g}')}\]"


@pytest.fixture
def world(tiny_runs, tiny_world_run, tmp_path, monkeypatch):  # noqa: F811 (fixtures imported above)
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    return World(Workspace(tmp_path), tiny_runs[0], tiny_world_run)


OK_STEP = [2.0, 0.0, 0.05]  # inside the tiny run's ranges (its training scenes drive 2-5 m a step)


def test_commanded_dx_1e9_is_refused_with_the_range(world, capsys):
    t = world.traj([OK_STEP, OK_STEP, [1e9, 0.0, 0.0]])
    _run_case(world.forecast("--trajectory", str(t)), Raises(
        ValueError, rf"traj\.json: step 3 dx = 1e\+09 m is outside the motion tokenizer's range {world.rng(0)} m; "
                    r"pass --clip-commands to clip$"), world.ws, capsys, (world.run,))


def test_commanded_negative_values_are_refused_and_counted(world, capsys):
    t = world.traj([[-3.0, 0.0, 0.0], [2.0, 0.0, -3.0], OK_STEP])
    _run_case(world.forecast("--trajectory", str(t)), Raises(
        ValueError, rf"step 1 dx = -3 m is outside the motion tokenizer's range {world.rng(0)} m \(1 more value\(s\) "
                    r"outside\); pass --clip-commands"), world.ws, capsys, (world.run,))


def test_clip_commands_clips_and_records_it(world, capsys):
    t = world.traj([OK_STEP, OK_STEP, [1e9, 0.0, 0.0]])
    before = _snapshot(world.run, world.ws.out)
    assert main(world.forecast("--trajectory", str(t), "--clip-commands")) == 0
    assert _snapshot(world.run, world.ws.out) == before
    err = capsys.readouterr().err
    hi = float(world.motion.range_max[0])
    assert f"step 3 dx 1e+09 clipped to {hi:.3g}" in err
    fc = load_forecast(world.ws.out / "fc" / "forecast.npz")
    assert fc.meta["poses"] == "commanded (clipped)"
    [rec] = fc.meta["clipped_commands"]
    assert rec == {"step": 3, "component": "dx", "commanded": 1e9, "clipped_to": hi, "by": 1e9 - hi}
    # the forecast steps the top dx bin's centre at step 3: half a bin inside the range's edge
    ann = json.loads((world.ws.out / "fc" / "annotations.json").read_text())
    infos = sorted(ann["scene_infos"][world.scene].values(), key=lambda f: f["timestamp"])
    p2, p3 = (np.asarray(infos[k]["ego_pose"]["translation"]) for k in (1, 2))
    w = float(world.motion.bin_width[0])
    assert np.linalg.norm(p3[:2] - p2[:2]) == pytest.approx(hi - w / 2, abs=1e-6)


def test_commands_in_range_are_not_marked_clipped(world):
    t = world.traj([OK_STEP] * 3)
    assert main(world.forecast("--trajectory", str(t))) == 0
    fc = load_forecast(world.ws.out / "fc" / "forecast.npz")
    assert fc.meta["poses"] == "commanded" and "clipped_commands" not in fc.meta


def test_forecast_scene_refuses_out_of_range_commands_in_python(world):
    from occtens.world.predictor import load_predictor

    index = SceneIndex.load(world.index)
    pred = load_predictor(world.run, index.grid)
    with pytest.raises(ValueError, match=r"commanded motion: step 2 dtheta = 4 rad is outside"):
        pred.forecast_scene(index, world.scene, 0, 2, np.array([OK_STEP, [2.0, 0.0, 4.0]]))
    assert pred.check_steps(pred.max_steps) == pred.max_steps == 10 * pred.model.cfg.context_frames


@pytest.mark.parametrize("kind", ["npy complex", "npy strings", "json strings", "json booleans"])
def test_trajectories_of_other_types_are_refused(world, capsys, kind):
    if kind == "npy complex":
        t = world.traj(np.array([OK_STEP] * 3) + 1j, "traj.npy")
        expect = r"traj\.npy: trajectory of dtype complex128, expected real numbers \(integer or float\): a complex"
    elif kind == "npy strings":
        t = world.traj(np.array([["2", "0", "0"]] * 3), "traj.npy")
        expect = r"traj\.npy: trajectory of dtype <U1, expected real numbers"
    else:
        v = ["2", "0", "0"] if kind == "json strings" else [True, False, False]
        t = world.traj([v] * 3)
        expect = (r"traj\.json: unreadable trajectory \(\"motion\" must be a list of \[dx, dy, dtheta\] lists of "
                  r"numbers\)")
    _run_case(world.forecast("--trajectory", str(t)), Raises(ValueError, expect), world.ws, capsys, (world.run,))


def test_forecast_steps_above_the_rollout_bound(world, capsys):
    cfg = json.loads((world.run / "config.json").read_text())["config"]
    c, h = cfg["context_frames"], cfg["history"]
    _run_case(world.forecast(steps=10 * c + 1), Raises(
        ValueError, rf"--steps {10 * c + 1}: this model forecasts 1\.\.{10 * c} frames \(10 x its {c}-frame context\): "
                    rf"past {c - h} steps its sliding window holds generated frames only"), world.ws, capsys,
        (world.run,))
    _run_case(world.forecast(steps=1000), Raises(ValueError, r"--steps 1000: this model forecasts"), world.ws, capsys,
              (world.run,))


def test_eval_control_counts_clipped_commands(world, tmp_path):
    """The lane changes / turns of eval control go beyond a motion tokenizer fitted on gentle driving:
    the report counts what was clipped, per command and component, and says so in "poses"."""
    from occtens.data.windows import collate_windows
    from occtens.eval.controllability import COMMANDS
    from occtens.eval.loop import make_windows

    out = tmp_path / "ctl.json"
    assert main(["eval", "control", "--data", str(world.index), "--predictor", str(world.run), "--history", "2",
                 "--future", "2", "--no-progress", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    # the count, by hand: every window's command values against the tokenizer's range
    index = SceneIndex.load(world.index)
    ds = make_windows(index, "val", EvalConfig(history=2, future=2))
    want = {k: np.zeros(3, int) for k in COMMANDS}
    lo, hi = world.motion.range_min, world.motion.range_max
    for i in range(len(ds)):
        batch = collate_windows([ds[i]])
        for k, make in COMMANDS.items():
            m = make(batch).numpy().reshape(-1, 3)
            want[k] += ((m < lo - 1e-9) | (m > hi + 1e-9)).sum(0)
    got = {k: [e["clipped_values"][c] for c in ("dx", "dy", "dtheta")] for k, e in rep["commands"].items()}
    assert got == {k: v.tolist() for k, v in want.items()}
    total = int(sum(v.sum() for v in want.values()))
    assert total > 0, "the case needs a command beyond the range"
    assert rep["clipped_commands"] == total and rep["poses"] == "commanded (clipped)"


def test_eval_control_of_a_baseline_clips_nothing(world):
    out = world.ws.out / "c.json"
    assert main(["eval", "control", "--data", str(world.index), "--predictor", "ego-warp-gt", "--no-progress",
                 "--history", "2", "--future", "2", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["poses"] == "commanded" and rep["clipped_commands"] == 0


# ------------------------------------------------------------------ control characters (finding 9)
EVIL = "s1\x1b[2J\x1b]0;owned\x07\u202e"


@pytest.mark.parametrize("text, want", [
    ("scene-0103", "scene-0103"), ("Zürich ü", "Zürich ü"), ("a\tb\nc", "a\\tb\\nc"),
    (EVIL, "s1\\x1b[2J\\x1b]0;owned\\x07\\u202e"), ("\x9b31m", "\\x9b31m"), ("\x7f", "\\x7f"),
])
def test_printable(text, want):
    assert printable(text) == want


def test_check_data_prints_control_characters_escaped(tmp_path, capsys):
    ws = Workspace(tmp_path)
    index = ws.index(lambda d: (d["scenes"][0].update(name=EVIL), d["splits"]["train"].__setitem__(0, EVIL)))
    assert main(ws.check(index, "--min-frames", "20")) == 1
    cap = capsys.readouterr()
    assert "scene s1\\x1b[2J\\x1b]0;owned\\x07\\u202e: too short (12 frames" in cap.out
    assert "\x1b" not in cap.out + cap.err and "\x07" not in cap.out and "\u202e" not in cap.out


def test_error_lines_print_control_characters_escaped(tmp_path, capsys):
    ws = Workspace(tmp_path)

    def edit(d):
        _jump(d)
        d["scenes"][1]["name"] = "s2\x1b[31m"
        d["splits"]["val"] = ["s2\x1b[31m"]

    assert main(_eval(ws, "forecast", ws.index(edit))) == 1
    err = capsys.readouterr().err
    assert "scene s2\\x1b[31m frame 5 (s2-tok005): ego jumps" in err and "\x1b" not in err
    assert len(err.strip().splitlines()) == 1


def test_forecast_prints_the_scene_name_escaped(world, capsys):
    d = json.loads(world.index.read_text())
    evil = world.scene + "\x1b[2J"
    for s in d["scenes"]:
        if s["name"] == world.scene:
            s["name"] = evil
    d["splits"]["val"] = [evil if n == world.scene else n for n in d["splits"]["val"]]
    world.index.write_text(json.dumps(d))
    assert main(["forecast", "--checkpoint", str(world.run), "--data", str(world.index), "--scene", evil,
                 "--steps", "2", "--out", str(world.ws.out / "fc")]) == 0
    out = capsys.readouterr().out
    assert f"frames of {world.scene}\\x1b[2J from frame 0" in out and "\x1b" not in out
