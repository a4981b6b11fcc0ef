"""Scene tokenizer speed and memory on this machine (prints figures; asserts nothing).

For a preset (default ``paper``): encode (labels -> indices) and decode (indices -> f_hat ->
labels) ms/frame in fp32 and under bf16 autocast, and one training step (forward + TokenizerLoss +
backward + AdamW step) at batch 1: median time and peak resident memory. The training step runs
in a fresh subprocess so its peak RSS (``VmHWM`` from /proc/self/status, i.e. the kernel's
high-water mark of resident memory) is not mixed with the encode/decode runs; the figure printed
beside it is the increase over the RSS just before the first step (model + optimiser + data).

``--loss`` adds, in the same run, the reconstruction loss's forward + backward on one batch of
logits: the autograd composition of the standalone reference terms against the fused two-pass
``fused_recon_loss`` that training uses, and their ratio.

    python benchmarks/bench_tokenizer.py [--preset paper] [--threads 2] [--repeats 3] [--batch 1] [--loss]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp

import torch

from occtens.eval.latency import time_call


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def _median_ms(fn, repeats: int, grad: bool = False) -> float:
    """Median milliseconds of ``fn()`` after one warm-up (:func:`occtens.eval.latency.time_call`)."""
    return 1000.0 * time_call(fn, repeats, warmup=1, grad=grad)


def _labels(cfg, batch: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    X, Y, Z = cfg.grid_spec().shape
    # a layered scene rather than noise: ground, free air, a few boxes (noise would overstate sort costs)
    lab = torch.full((batch, X, Y, Z), cfg.free_index, dtype=torch.uint8)
    lab[..., 0] = 11
    for _ in range(20):
        x, y = torch.randint(0, X - 8, (2,), generator=g).tolist()
        c = int(torch.randint(0, cfg.free_index, (1,), generator=g))
        lab[:, x:x + 8, y:y + 4, 1:min(Z, 5)] = c
    return lab


def _train_step_worker(preset: str, threads: int, repeats: int, batch: int, precision: str, q) -> None:
    torch.set_num_threads(threads)
    from occtens.presets import get_preset
    from occtens.tokenizer import SceneTokenizer, TokenizerLoss

    p = get_preset(preset)
    cfg = p.tokenizer
    torch.manual_seed(0)
    model = SceneTokenizer(cfg).train()
    loss_fn = TokenizerLoss(p.tokenizer_recipe.loss, cfg.free_index)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    x = _labels(cfg, batch)
    rss0 = _status_kib("VmRSS")

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = model(x)
        loss, _ = loss_fn(out, x)
        loss.backward()
        opt.step()

    ms = _median_ms(step, repeats, grad=True)
    q.put({"ms": ms, "peak_mib": _status_kib("VmHWM") / 1024, "rss_before_mib": rss0 / 1024})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1, help="frames per call for encode/decode and the train step")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--loss", action="store_true", help="also time the reference vs the fused loss")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from occtens.presets import get_preset
    from occtens.tokenizer import SceneTokenizer

    preset = get_preset(args.preset)
    cfg = preset.tokenizer
    torch.manual_seed(0)
    model = SceneTokenizer(cfg).eval()
    n_params = sum(p.numel() for p in model.parameters())
    x = _labels(cfg, args.batch)
    print(f"preset {args.preset}: grid {cfg.grid_spec().shape}, scales {cfg.scales}, V {cfg.codebook_size}, "
          f"C {cfg.code_dim}, channels {cfg.channels}; {n_params / 1e6:.2f} M parameters; "
          f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, median of {args.repeats}")
    for precision in ("fp32", "bf16"):
        ctx = dict(device_type="cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
        with torch.no_grad():
            with torch.autocast(**ctx):
                idx = model.encode(x)
            enc = _median_ms(lambda: _run_autocast(ctx, lambda: model.encode(x)), args.repeats)
            dec = _median_ms(lambda: _run_autocast(ctx, lambda: model.decode_labels(model.indices_to_fhat(idx))),
                             args.repeats)
        print(f"  {precision:4s} encode {enc / args.batch:8.1f} ms/frame   decode {dec / args.batch:8.1f} ms/frame")
    if args.loss:
        _bench_loss(cfg, preset.tokenizer_recipe.loss, x, args.repeats)
    if args.skip_train:
        return
    ctx_mp = mp.get_context("spawn")
    for precision in ("fp32", "bf16"):
        q = ctx_mp.Queue()
        p = ctx_mp.Process(target=_train_step_worker, args=(args.preset, args.threads, args.repeats, args.batch, precision, q))
        p.start()
        r = q.get()
        p.join()
        print(f"  {precision:4s} train step (fwd + loss + bwd + AdamW) at batch {args.batch}: {r['ms']:8.1f} ms; "
              f"peak RSS {r['peak_mib']:.0f} MiB (VmHWM; {r['peak_mib'] - r['rss_before_mib']:.0f} MiB above the "
              f"{r['rss_before_mib']:.0f} MiB before the first step)")


def _bench_loss(cfg, w, labels, repeats: int) -> None:
    import torch.nn.functional as F

    from occtens.tokenizer.losses import fused_recon_loss, geo_scal_loss, lovasz_softmax, sem_scal_loss

    B = labels.shape[0]
    X, Y, Z = cfg.grid_spec().shape
    K = cfg.num_classes
    y = labels.long()
    base = torch.randn(B, X, Y, Z, K, generator=torch.Generator().manual_seed(1))

    def reference():
        z = base.clone().requires_grad_()
        logits = z.permute(0, 4, 1, 2, 3)
        total = (w.ce * F.cross_entropy(logits, y) + w.lovasz * lovasz_softmax(logits, y, max_voxels=w.lovasz_voxels)
                 + w.geo_scal * geo_scal_loss(logits, y, cfg.free_index) + w.sem_scal * sem_scal_loss(logits, y))
        total.backward()

    def fused():
        z = base.clone().requires_grad_()
        total, _ = fused_recon_loss(z.view(-1, K), y.reshape(-1), w, cfg.free_index)
        total.backward()

    ref_ms, fused_ms = _median_ms(reference, repeats, grad=True), _median_ms(fused, repeats, grad=True)
    print(f"  loss fwd + bwd on {B} x {X * Y * Z} voxels x {K} classes (lovasz_voxels {w.lovasz_voxels}): "
          f"reference autograd {ref_ms:.1f} ms, fused {fused_ms:.1f} ms ({ref_ms / fused_ms:.2f}x)")


def _run_autocast(ctx, fn):
    with torch.autocast(**ctx):
        return fn()


if __name__ == "__main__":
    main()
