"""The CUDA path (skipped without a GPU; run by scripts/gpu_check.sh): the tokenizer's and the
world model's forward + backward on CUDA equal the CPU's, cached generation equals teacher
forcing on CUDA, the bf16 autocast step is finite, and an NCCL process group of one rank reduces.

TF32 is switched off for the comparisons (on an Ampere+ GPU it rounds matmul inputs to 10
mantissa bits, which is a precision choice, not a bug); what is left is float32 summation order,
so the tolerances are a few 1e-4 relative, while a wrong device placement, mask or cache would be
off by the values' own size.
"""

from __future__ import annotations

import socket

import pytest
import torch

from occtens.presets import get_preset
from occtens.world.generate import run_generation
from occtens.world.model import TENSFormer

from .conftest import random_window, tiny_world_config, world_batch
from .test_world_model import _forced_chooser

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

CUDA = torch.device("cuda")


@pytest.fixture(autouse=True)
def _no_tf32():
    before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def _close(a: torch.Tensor, b: torch.Tensor, rel: float = 2e-4) -> bool:
    a, b = a.detach().cpu().float(), b.detach().cpu().float()
    return float((a - b).abs().max()) <= rel * max(float(b.abs().max()), 1e-6)


def _tokenizer_pass(device: torch.device):
    """(loss, {name: grad}) of one tiny-preset tokenizer step on fixed labels, on ``device``."""
    from occtens.tokenizer.losses import TokenizerLoss
    from occtens.tokenizer.scene import SceneTokenizer

    p = get_preset("tiny")
    torch.manual_seed(0)
    tok = SceneTokenizer(p.tokenizer).to(device).train()
    g = torch.Generator().manual_seed(3)
    labels = torch.randint(0, p.tokenizer.grid_spec().num_classes, (2, *p.tokenizer.grid_spec().shape), generator=g,
                           dtype=torch.uint8).to(device)
    loss, _ = TokenizerLoss(p.tokenizer_recipe.loss, p.tokenizer.free_index)(tok(labels), labels)
    loss.backward()
    return loss, {n: q.grad for n, q in tok.named_parameters() if q.grad is not None}


def test_tokenizer_forward_backward_on_cuda_equals_cpu():
    lc, gc = _tokenizer_pass(torch.device("cpu"))
    lg, gg = _tokenizer_pass(CUDA)
    assert _close(lg, lc) and set(gg) == set(gc) and gc
    bad = [n for n in gc if not _close(gg[n], gc[n], rel=2e-3)]
    assert not bad, f"gradients differ beyond float32 round-off: {bad[:5]}"


def _world_pass(device: torch.device, bf16: bool = False):
    from occtens.bench.train_step import random_batch
    from occtens.train.world_stage import teacher_forced_logits, world_loss
    from occtens.tokenizer.scene import SceneTokenizer
    from occtens.world.config import WorldRecipe

    p = get_preset("tiny")
    torch.manual_seed(0)
    tok = SceneTokenizer(p.tokenizer).to(device).eval().requires_grad_(False)
    cfg = p.world  # a preset's world model is sized for its own tokenizer
    torch.manual_seed(1)
    model = TENSFormer(cfg).to(device)
    window = cfg.history + cfg.future
    batch = random_batch(cfg, window).to(device)
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else torch.autocast(device.type, enabled=False)
    with ctx:
        loss, _ = world_loss(teacher_forced_logits(model, tok, cfg, batch), batch, cfg, WorldRecipe(window=window))
    loss.backward()
    return loss, {n: q.grad for n, q in model.named_parameters() if q.grad is not None}


def test_world_model_forward_backward_on_cuda_equals_cpu():
    lc, gc = _world_pass(torch.device("cpu"))
    lg, gg = _world_pass(CUDA)
    assert _close(lg, lc) and set(gg) == set(gc) and gc
    bad = [n for n in gc if not _close(gg[n], gc[n], rel=2e-3)]
    assert not bad, f"gradients differ beyond float32 round-off: {bad[:5]}"


def test_bf16_autocast_world_step_on_cuda_is_finite_and_near_fp32():
    l32, _ = _world_pass(CUDA)
    l16, g16 = _world_pass(CUDA, bf16=True)
    assert torch.isfinite(l16) and all(torch.isfinite(g).all() for g in g16.values())
    assert abs(float(l16) - float(l32)) < 0.05 * abs(float(l32))


def test_cached_generation_matches_teacher_forcing_on_cuda():
    from occtens.tokenizer.scene import SceneTokenizer

    torch.manual_seed(0)
    tok = SceneTokenizer(get_preset("tiny").tokenizer).eval().requires_grad_(False).to(CUDA)
    torch.manual_seed(1)
    model = TENSFormer(tiny_world_config(tok)).eval().to(CUDA)
    B, T, H = 1, 4, 2
    occ, pose, nxt = (x.to(CUDA) for x in random_window(tok, model, B, T, seed=6))
    with torch.no_grad():
        ref = model(world_batch(occ, pose, nxt))
        got_occ = torch.zeros_like(ref.occ)
        got_pose = [torch.zeros_like(p) for p in ref.pose]
        gen = run_generation(model, tok, occ[:, :H], pose[:, :H], T - H,
                             _forced_chooser(model, occ, pose, H, got_occ, got_pose))
    assert torch.equal(gen.occ_idx.cpu(), occ[:, H:].cpu())
    assert (got_occ[:, H:] - ref.occ[:, H:]).abs().max() < 1e-4
    assert max((g[:, H:] - r[:, H:]).abs().max() for g, r in zip(got_pose, ref.pose)) < 1e-4


def test_nccl_process_group_of_one_rank_reduces():
    import torch.distributed as dist

    from occtens.distributed import backend_for

    assert backend_for(CUDA) == "nccl" and dist.is_nccl_available()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dist.init_process_group("nccl", init_method=f"tcp://127.0.0.1:{port}", rank=0, world_size=1,
                            device_id=torch.device("cuda", torch.cuda.current_device()))
    try:
        t = torch.arange(4, dtype=torch.float32, device=CUDA)
        dist.all_reduce(t)
        dist.barrier()
        assert t.tolist() == [0.0, 1.0, 2.0, 3.0] and dist.get_backend() == "nccl"
    finally:
        dist.destroy_process_group()


def test_token_cache_made_on_cuda_equals_the_cpu_one(tiny_runs, tmp_path):
    """``occtens tokenize --device cuda`` (tokenize_split): the tokens and warp priors made on CUDA are
    the CPU's (TF32 off; a near-tie between two codes may flip, so at most 1 in 1000 tokens may
    differ), the manifest records the CUDA device, and the cache loads for the same tokenizer."""
    from occtens.data.index import SceneIndex
    from occtens.tokenizer.cache import load_scene_tokens, load_token_cache, tokenize_split
    from occtens.tokenizer.motion import MotionTokenizer
    from occtens.tokenizer.scene import load_frozen_tokenizer

    index_path, tok_dir = tiny_runs
    index = SceneIndex.load(index_path)
    motion = MotionTokenizer.load(tok_dir / "motion_tokenizer.json")
    tok = load_frozen_tokenizer(tok_dir)
    cpu = tokenize_split(tok, index, "train", tmp_path / "cpu", motion, batch_size=3, device="cpu", priors=True)
    gpu = tokenize_split(tok, index, "train", tmp_path / "cuda", motion, batch_size=3, device=CUDA, priors=True)
    assert gpu["device"].startswith("cuda") and cpu["device"] == "cpu"
    assert load_token_cache(tmp_path / "cuda", tok.cpu())["device"] == gpu["device"]
    K = len(tok.cfg.scales)
    differ = total = 0
    for a, b in zip(cpu["scenes"], gpu["scenes"]):
        assert a["name"] == b["name"] and a["frames"] == b["frames"]
        da, db = load_scene_tokens(tmp_path / "cpu", a, K), load_scene_tokens(tmp_path / "cuda", b, K)
        assert list(da["frame_tokens"]) == list(db["frame_tokens"])
        assert (da["motion_tokens"] == db["motion_tokens"]).all()
        for key in ("idx", "prior"):
            for x, y in zip(da[key], db[key]):
                assert x.shape == y.shape
                differ += int((x != y).sum())
                total += x.size
    assert total and differ <= total / 1000, f"{differ} of {total} cached tokens differ between CPU and CUDA"
