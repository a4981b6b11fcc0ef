"""Does ``torch.compile`` pay for the forecast? Eager against compiled, stage by stage, in one run.

At a preset's sizes with random weights (``occtens.bench.forecast_setup``), float32, each stage is
compiled with the default inductor backend and timed against its eager self, alternately (median wall
and CPU seconds of ``--repeats`` after one warm-up each, :func:`occtens.eval.latency.compare_calls`):

- ``encode``: ``SceneTokenizer.encode`` of the 4 history frames (static shapes);
- ``decode``: ``SceneTokenizer.decode_labels`` of the 6 generated frames (static shapes);
- ``generate``: every transformer block of the three stacks compiled with ``dynamic=True`` (the
  blocks see a new query length and cached prefix at every step; static shapes would recompile
  per step).

It prints the compile time (the first call), both medians, the ratio, how many forecasts the
compile time takes to pay back, and whether the compiled stage gives the same tokens / labels. A
warm inductor cache (``/tmp/torchinductor_<user>``) shortens the compile time of a second run: clear
it for the cold figure.

    python benchmarks/bench_compile.py [--preset paper] [--threads 2] [--repeats 3] [--only encode,decode,generate]
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from occtens.bench import forecast_setup
from occtens.eval.latency import compare_calls
from occtens.world.model import unflatten_scales


def _report(name: str, compile_s: float, t: dict[str, tuple[float, float]], same: bool) -> None:
    eager, compiled = t["wall"]
    saved = eager - compiled
    payback = f"pays back after {compile_s / saved:.0f} forecasts" if saved > 0 else "never pays back"
    print(f"{name:9s} compile + first call {compile_s:6.1f} s; eager {eager:.3f} s, compiled {compiled:.3f} s "
          f"= {eager / compiled:.2f}x (CPU time {t['cpu'][0] / t['cpu'][1]:.2f}x); {payback}; "
          f"same output: {same}")
    sys.stdout.flush()


def _timed_first(fn) -> tuple[object, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


@torch.no_grad()
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", default="encode,decode,generate")
    args = ap.parse_args(argv)
    if args.threads < 1 or args.repeats < 1:
        raise SystemExit("--threads and --repeats must be >= 1")
    torch.set_num_threads(args.threads)
    only = set(args.only.split(","))
    su = forecast_setup(args.preset)
    tok, model = su.tok, su.model
    encode, generate, decode = (fn for _, fn in su.stages)
    print(f"{args.preset}, fp32, {torch.get_num_threads()} thread(s), median of {args.repeats}, "
          f"torch {torch.__version__}")
    hist = encode(su.inputs)
    occ = generate(hist)
    if "encode" in only:
        labels = su.inputs.flatten(0, 1)
        eager_fn, compiled_fn = tok.encode, torch.compile(tok.encode)
        ref = eager_fn(labels)
        out, first = _timed_first(lambda: compiled_fn(labels))
        same = all(torch.equal(a, b) for a, b in zip(ref, out))
        _report("encode", first, compare_calls(lambda: eager_fn(labels), lambda: compiled_fn(labels), args.repeats), same)
    if "decode" in only:
        eager_fn, compiled_fn = tok.decode_labels, torch.compile(tok.decode_labels)
        f_hat = tok.indices_to_fhat(unflatten_scales(occ.flatten(0, 1), model.cfg.scales))  # as the decode stage
        ref = eager_fn(f_hat)
        out, first = _timed_first(lambda: compiled_fn(f_hat))
        _report("decode", first, compare_calls(lambda: eager_fn(f_hat), lambda: compiled_fn(f_hat), args.repeats),
                bool(torch.equal(ref, out)))
    if "generate" in only:
        blocks = [b for st in (model.temporal, model.spatial, model.generation) if st is not None for b in st.blocks]
        eager_fwd = [b.forward for b in blocks]
        compiled_fwd = [torch.compile(b.forward, dynamic=True) for b in blocks]

        def use(fwds):
            for b, f in zip(blocks, fwds):
                b.forward = f

        def run(fwds):
            use(fwds)
            return generate(hist)

        out, first = _timed_first(lambda: run(compiled_fwd))
        same = bool(torch.equal(out, occ))
        t = compare_calls(lambda: run(eager_fwd), lambda: run(compiled_fwd), args.repeats)
        use(eager_fwd)
        _report("generate", first, t, same)
    return 0


if __name__ == "__main__":
    sys.exit(main())
