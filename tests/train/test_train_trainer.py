"""The trainer on a toy stage: bit-exact resume, NaN/inf guard, data errors, limits, export, validation."""

from __future__ import annotations

import csv
import dataclasses
import sys
import warnings
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_toy_stage import ToyConfig, ToyData, ToyNet, ToyStage  # noqa: E402

from occtens import precision  # noqa: E402
from occtens.pretrained import CheckpointError, load_pretrained_state  # noqa: E402
from occtens.train.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint  # noqa: E402
from occtens.train.config import TrainConfig  # noqa: E402
from occtens.train.trainer import NonFiniteError, Trainer, _stop_reason, seed_everything  # noqa: E402


def _cfg(**kw) -> TrainConfig:
    base = dict(batch_size=4, lr=1e-2, warmup_steps=2, max_steps=6, log_every=2, val_every=0, ckpt_every=1000,
                keep_checkpoints=5, num_workers=0, device="cpu", seed=7)
    base.update(kw)
    return TrainConfig(**base)


def _trainer(run_dir, cfg, stage=None, **kw) -> Trainer:
    return Trainer(stage or ToyStage(cfg=ToyConfig(dropout=0.3)), cfg, run_dir, progress=False, tensorboard=False, **kw)


def _rows(run_dir):
    with open(Path(run_dir) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def _assert_same_training_state(dir_a, dir_b):
    a, b = load_checkpoint(latest_checkpoint(Path(dir_a) / "checkpoints")), load_checkpoint(
        latest_checkpoint(Path(dir_b) / "checkpoints"))
    assert a["step"] == b["step"] and (a["epoch"], a["batch_in_epoch"]) == (b["epoch"], b["batch_in_epoch"])
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), f"weights differ in {k}"
    for pid, st in a["optimizer"]["state"].items():
        for k, v in st.items():
            assert torch.equal(v, b["optimizer"]["state"][pid][k]), f"optimizer state differs in {pid}.{k}"
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]
    assert torch.equal(a["ranks"][0]["rng"]["torch"], b["ranks"][0]["rng"]["torch"])


def _stage20():
    return ToyStage(n_train=20, cfg=ToyConfig(dropout=0.3))


@pytest.mark.parametrize("num_workers, stop_at, grad_accum", [(0, 3, 1), (0, 5, 1), (2, 3, 1), (0, 3, 2), (0, 5, 2)])
def test_stop_and_resume_is_bit_exact(tmp_path, num_workers, stop_at, grad_accum):
    """6 steps at once == stop at `stop_at` + resume to 6 (dropout on: RNG state must be restored).

    20 samples / batch 4 = 5 steps per epoch: stop_at=5 stops exactly on the epoch boundary and
    the resumed run must start epoch 1's (reshuffled) order; log_every=2 with stop_at=3 splits a
    metric window across the checkpoint. With grad_accum=2 the position counts micro-batches of 2
    (10 per epoch) and every micro-batch draws its own dropout masks.
    """
    cfg = _cfg(num_workers=num_workers, val_every=4, grad_accum=grad_accum)
    full = _trainer(tmp_path / "full", cfg, stage=_stage20()).fit()
    first = _trainer(tmp_path / "split", cfg, stage=_stage20()).fit(stop_at_step=stop_at)
    assert first.step == stop_at and first.stopped_by == "stop_at" and first.checkpoint is not None
    second = _trainer(tmp_path / "split", cfg, stage=_stage20(), resume=True).fit()
    assert full.step == second.step == 6
    _assert_same_training_state(tmp_path / "full", tmp_path / "split")
    ra, rb = _rows(tmp_path / "full"), _rows(tmp_path / "split")
    keys = lambda rows: [(r["step"], r["split"]) for r in rows]  # noqa: E731
    # no duplicated (step, split) after resume: the stop at `stop_at` adds one extra train row only
    assert len(set(keys(rb))) == len(keys(rb))
    la = {r["step"]: r["loss"] for r in ra if r["split"] == "train"}
    lb = {r["step"]: r["loss"] for r in rb if r["split"] == "train"}
    for s in ("2", "4", "6"):  # same logged losses, including the window split by the checkpoint
        assert la[s] == lb[s]
    va = {r["step"]: r["mse"] for r in ra if r["split"] == "val"}
    vb = {r["step"]: r["mse"] for r in rb if r["split"] == "val"}
    assert set(va) == {"4", "6"}  # validation at val_every=4 and at the end
    assert all(vb[s] == va[s] for s in va)  # (the stopped run also validated at its stop)


def test_gradient_accumulation_equals_the_whole_batch(tmp_path):
    """Batch 4 as 2 micro-batches of 2 == batch 4 in one pass, over 6 steps (epoch 1 starts at step 6).

    The micro-batches of a step are the samples of the one-pass batch (the position counts
    micro-batches: 10 per epoch of 20), and each loss divided by 2 makes the summed gradient the
    batch mean: weights equal to float round-off (1e-6, where a wrong order moves them ~1e-2),
    and the logged gradient norm equal too (it would double without the division, which AdamW's
    scale invariance would hide in the weights). Logged means over micro-batches equal the batch's,
    and so does validation, which runs in micro-batches too.
    """
    cfg = _cfg(max_steps=6, log_every=1)
    whole, accum = ToyStage(n_train=20), ToyStage(n_train=20)
    a = _trainer(tmp_path / "whole", cfg, stage=whole).fit()
    b = _trainer(tmp_path / "accum", dataclasses.replace(cfg, grad_accum=2), stage=accum).fit()
    assert (whole.calls, accum.calls) == (6, 12)
    ta = load_checkpoint(latest_checkpoint(tmp_path / "whole" / "checkpoints"))
    tb = load_checkpoint(latest_checkpoint(tmp_path / "accum" / "checkpoints"))
    assert (ta["epoch"], ta["batch_in_epoch"], tb["epoch"], tb["batch_in_epoch"]) == (1, 1, 1, 2)
    seed_everything(cfg.seed)  # as the trainer does before build_model: the initial weights
    init = ToyNet(ToyConfig()).state_dict()
    moved = 0.0
    for k in ta["model"]:
        torch.testing.assert_close(tb["model"][k], ta["model"][k], rtol=0, atol=1e-6)
        moved = max(moved, (ta["model"][k] - init[k]).abs().max().item())
    assert moved > 1e-2
    ra = {r["step"]: r for r in _rows(tmp_path / "whole") if r["split"] == "train"}
    rb = {r["step"]: r for r in _rows(tmp_path / "accum") if r["split"] == "train"}
    assert set(ra) == set(rb) == {str(s) for s in range(1, 7)}
    for s in ra:
        for key in ("loss", "grad_norm", "mse_sum", "abs_err", "epoch"):
            assert float(rb[s][key]) == pytest.approx(float(ra[s][key]), rel=1e-5, abs=1e-9), (s, key)
        assert rb[s]["lr"] == ra[s]["lr"] and float(rb[s]["samples_per_s"]) > 0
    assert a.last_val_metrics.keys() == b.last_val_metrics.keys() == {"mse"}
    assert b.last_val_metrics["mse"] == pytest.approx(a.last_val_metrics["mse"], rel=1e-5)


def test_batch_not_divisible_by_accumulation_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="grad_accum 3 does not divide batch_size 4"):
        _trainer(tmp_path, _cfg(grad_accum=3))
    assert not tmp_path.joinpath("metrics.csv").exists() and not tmp_path.joinpath("checkpoints").exists()


def test_crash_and_resume_from_last_periodic_checkpoint(tmp_path):
    """A process that dies in step 5 (after the step-4 checkpoint) resumes to the uninterrupted result."""
    cfg = _cfg(ckpt_every=2)
    _trainer(tmp_path / "full", cfg).fit()
    crashing = ToyStage(cfg=ToyConfig(dropout=0.3), crash_at_call=5)
    with pytest.raises(RuntimeError, match="simulated crash"):
        _trainer(tmp_path / "crash", cfg, stage=crashing).fit()
    assert latest_checkpoint(tmp_path / "crash" / "checkpoints").name == "step_00000004"
    assert not (tmp_path / "crash" / "model.safetensors").exists()  # no export from a crashed run
    res = _trainer(tmp_path / "crash", cfg, resume=True).fit()
    assert res.step == 6
    _assert_same_training_state(tmp_path / "full", tmp_path / "crash")
    steps = [(r["step"], r["split"]) for r in _rows(tmp_path / "crash")]
    assert len(steps) == len(set(steps))


def test_nan_loss_stops_naming_the_step_without_checkpoint(tmp_path):
    cfg = _cfg(ckpt_every=1)
    with pytest.raises(NonFiniteError, match=r"step 3: the loss is not finite.*last good checkpoint: .*step_00000002"):
        _trainer(tmp_path, cfg, stage=ToyStage(nan_at_call=3)).fit()
    assert [s for s, _ in list_checkpoints(tmp_path / "checkpoints")] == [1, 2]
    assert latest_checkpoint(tmp_path / "checkpoints").name == "step_00000002"
    assert not (tmp_path / "model.safetensors").exists()
    # the last checkpoint is clean and the run resumes from it
    state = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    assert all(torch.isfinite(v).all() for v in state["model"].values())


def test_inf_gradient_stops_naming_the_step(tmp_path):
    cfg = _cfg(ckpt_every=1)
    tr = _trainer(tmp_path, cfg, stage=ToyStage(inf_grad_at_call=2))
    before = {k: v.clone() for k, v in tr.raw_model.state_dict().items()}
    with pytest.raises(NonFiniteError, match=r"step 2: the gradient norm is not finite"):
        tr.fit()
    assert [s for s, _ in list_checkpoints(tmp_path / "checkpoints")] == [1]
    # the in-memory weights are step 1's, not poisoned: the update of step 2 never happened
    assert all(torch.isfinite(v).all() for v in tr.raw_model.state_dict().values())
    assert any(not torch.equal(before[k], v) for k, v in tr.raw_model.state_dict().items())


def test_empty_and_too_small_datasets_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="the toy training set is empty"):
        _trainer(tmp_path / "a", _cfg(), stage=ToyStage(n_train=0))
    with pytest.raises(ValueError, match="has 3 sample.*fewer than one global batch of 4"):
        _trainer(tmp_path / "b", _cfg(), stage=ToyStage(n_train=3))


def test_existing_run_needs_resume_and_same_config(tmp_path):
    _trainer(tmp_path, _cfg(max_steps=2, warmup_steps=1)).fit()
    with pytest.raises(ValueError, match="already holds a training run; pass --resume"):
        _trainer(tmp_path, _cfg(max_steps=2, warmup_steps=1))
    with pytest.raises(CheckpointError, match=r"different training config \(lr: 0.01 -> 0.02\)"):
        _trainer(tmp_path, _cfg(max_steps=2, warmup_steps=1, lr=2e-2), resume=True)
    with pytest.raises(CheckpointError, match="model config differs.*hidden"):
        _trainer(tmp_path, _cfg(max_steps=2, warmup_steps=1), stage=ToyStage(cfg=ToyConfig(hidden=8)), resume=True)
    # extending max_steps is allowed: the run continues from step 2 to 4
    res = _trainer(tmp_path, _cfg(max_steps=4, warmup_steps=1), resume=True).fit()
    assert res.step == 4


def test_checkpoint_without_a_newer_field_resumes_with_its_default(tmp_path):
    """A checkpoint written before grad_accum existed trained with its default (1): it resumes under
    grad_accum 1; another grad_accum (the data position's unit) is refused, naming the field."""
    cfg = _cfg(max_steps=2, warmup_steps=1)
    _trainer(tmp_path, cfg).fit()
    ckpt = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    del ckpt["train_config"]["grad_accum"]
    tr = _trainer(tmp_path, dataclasses.replace(cfg, max_steps=3), resume=True)
    tr._check_resumable(ckpt, tmp_path / "old")  # no error
    with pytest.raises(CheckpointError, match=r"different training config \(grad_accum: 1 -> 2\)"):
        _trainer(tmp_path, dataclasses.replace(cfg, grad_accum=2), resume=True)


def test_stop_reason_prefers_the_time_budget():
    assert _stop_reason(False, False) is None
    assert _stop_reason(True, False) == _stop_reason(True, True) == "max_minutes"
    assert _stop_reason(False, True) == "signal"


def test_max_minutes_is_a_normal_resumable_end(tmp_path):
    cfg = _cfg(max_minutes=1e-9)  # expires during the first step
    res = _trainer(tmp_path, cfg).fit()
    assert res.stopped_by == "max_minutes" and res.step == 1
    assert latest_checkpoint(tmp_path / "checkpoints").name == "step_00000001"
    assert (tmp_path / "model.safetensors").is_file()
    res2 = _trainer(tmp_path, _cfg(), resume=True).fit()  # max_minutes may change on resume
    assert res2.step == 6 and res2.stopped_by == "max_steps"


def test_export_and_validation_sums(tmp_path):
    """The export loads with load_pretrained_state; val mse is the mean over all 10 val samples

    (batches of 4, 4, 2: a mean of batch means would weigh the last two samples double).
    """
    cfg = _cfg(max_steps=3, warmup_steps=1)
    stage = ToyStage(n_val=10)
    res = _trainer(tmp_path, cfg, stage=stage).fit()
    model = load_pretrained_state(tmp_path, ToyNet(stage.cfg), stage.cfg).eval()
    val = ToyData(10, stage.cfg.dim_in, seed=456)
    with torch.no_grad():
        want = ((model(val.x) - val.y) ** 2).mean().item()
    assert res.last_val_metrics["mse"] == pytest.approx(want, rel=1e-6)
    rows = _rows(tmp_path)
    assert rows[-1]["split"] == "val" and float(rows[-1]["mse"]) == pytest.approx(want, rel=1e-6)


@pytest.mark.filterwarnings("ignore:precision 'bf16'")  # on a CPU without bf16 instructions (tested below)
def test_bf16_autocast_trains_on_cpu(tmp_path):
    res = _trainer(tmp_path, _cfg(precision="bf16", max_steps=2, warmup_steps=1)).fit()
    assert res.step == 2 and all(torch.isfinite(torch.tensor(v)) for v in res.last_train_metrics.values())


@pytest.mark.parametrize("native", [True, False])
def test_bf16_on_a_cpu_without_it_is_warned_about(tmp_path, monkeypatch, native):
    """bf16 on a CPU without bf16 instructions runs tens of times slower than fp32: the trainer says so, once."""
    monkeypatch.setattr(precision, "cpu_bf16_native", lambda: native)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _trainer(tmp_path / "bf16", _cfg(precision="bf16", max_steps=1, warmup_steps=1))
        _trainer(tmp_path / "fp32", _cfg(precision="fp32", max_steps=1, warmup_steps=1))
    slow = [str(w.message) for w in caught if "no native bf16" in str(w.message)]
    assert len(slow) == (0 if native else 1)
    assert native or ("precision 'bf16'" in slow[0] and "--precision fp32" in slow[0])


def test_fp16_needs_cuda(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA present: fp16 is allowed")
    with pytest.raises(ValueError, match="fp16' needs CUDA"):
        _trainer(tmp_path, _cfg(precision="fp16"))


def test_tensorboard_has_no_duplicate_steps_after_resume(tmp_path):
    """Steps 5 logged before a crash in step 6 (last checkpoint: 4) are purged when the run resumes."""
    from tensorboard.backend.event_processing import event_accumulator

    cfg = _cfg(log_every=1, ckpt_every=2)
    with pytest.raises(RuntimeError, match="simulated crash"):
        Trainer(ToyStage(crash_at_call=6), cfg, tmp_path, progress=False).fit()
    Trainer(ToyStage(), cfg, tmp_path, progress=False, resume=True).fit()
    ea = event_accumulator.EventAccumulator(str(tmp_path / "tb"))
    ea.Reload()
    assert [e.step for e in ea.Scalars("train/loss")] == [1, 2, 3, 4, 5, 6]
    csv_steps = [r["step"] for r in _rows(tmp_path) if r["split"] == "train"]
    assert csv_steps == ["1", "2", "3", "4", "5", "6"]


def test_checkpoint_of_another_stage_is_refused(tmp_path):
    """A checkpoint resumes only into the stage that wrote it (its "stage" key names it)."""
    cfg = _cfg(max_steps=2, warmup_steps=1)
    _trainer(tmp_path, cfg).fit()
    ckpt = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    tr = _trainer(tmp_path, dataclasses.replace(cfg, max_steps=3), resume=True)
    tr._check_resumable(ckpt, tmp_path / "own")  # no error
    ckpt["stage"] = "tokenizer"
    with pytest.raises(CheckpointError, match="is a 'tokenizer' checkpoint, not 'toy'"):
        tr._check_resumable(ckpt, tmp_path / "other")


class _StepRecordingToy(ToyStage):
    def __init__(self) -> None:
        super().__init__()
        self.steps: list[int] = []

    def training_step(self, model, batch, step):
        self.steps.append(step)
        return super().training_step(model, batch, step)


def test_training_step_gets_the_updates_done_also_after_resume(tmp_path):
    """Each micro-batch of a step is told the updates done before it (the stages' schedules, e.g.
    the quantizer warm-up, are functions of it); a resumed run continues the count."""
    cfg = _cfg(max_steps=3, grad_accum=2, ckpt_every=2)
    first = _StepRecordingToy()
    _trainer(tmp_path, cfg, stage=first).fit(stop_at_step=2)
    assert first.steps == [0, 0, 1, 1]
    resumed = _StepRecordingToy()
    _trainer(tmp_path, cfg, stage=resumed, resume=True).fit()
    assert resumed.steps == [2, 2]


def test_resume_refuses_a_checkpoint_with_non_finite_weights(tmp_path):
    """A checkpoint whose weights hold a NaN (saved by a run that diverged, or damaged and then
    re-saved with a valid manifest) is refused on resume naming the tensor, before any step."""
    from occtens.train.checkpoint import save_checkpoint

    cfg = _cfg()
    _trainer(tmp_path, cfg).fit(stop_at_step=2)
    ckpt = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    name = next(k for k, v in ckpt["model"].items() if v.is_floating_point())
    ckpt["model"][name].view(-1)[0] = float("nan")
    ckpt["step"] = 3
    save_checkpoint(tmp_path / "checkpoints", 3, ckpt, keep=5)
    with pytest.raises(CheckpointError, match=rf"step_00000003: parameter {name} holds 1 non-finite value"):
        _trainer(tmp_path, cfg, resume=True)


def test_the_trainer_moves_a_batch_type_that_moves_itself():
    """The trainer puts a WorldBatch (a dataclass with ``to``) on its device like a dict of tensors,
    so a stage never moves batches itself; ``meta`` stands in for an accelerator."""
    import torch

    from occtens.train.trainer import _to_device
    from occtens.world.model import WorldBatch

    batch = WorldBatch(occ=torch.zeros(2, 3, 5, dtype=torch.long), pose=torch.zeros(2, 3, 3, dtype=torch.long))
    moved = _to_device({"w": batch, "t": [torch.ones(1)]}, torch.device("meta"))
    assert isinstance(moved["w"], WorldBatch) and moved["w"].occ.is_meta and moved["w"].pose.is_meta
    assert moved["w"].prior is None and moved["t"][0].is_meta
