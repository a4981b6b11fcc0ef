"""Dead-code restart under 2-process gloo: every rank ends with the same codebook."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

REPO = Path(__file__).resolve().parents[2]


def _worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    sys.path.insert(0, str(REPO))
    import torch.distributed as dist

    from occtens.tokenizer import SceneTokenizer, TokenizerConfig

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        cfg = TokenizerConfig(grid_shape=(16, 16, 4), embed_dim=4, channels=(8, 8, 8, 8), head_dim=4, code_dim=8,
                              codebook_size=64, scales=(1, 2), phi_count=2)
        torch.manual_seed(0)  # same initial weights on every rank, as DDP guarantees
        m = SceneTokenizer(cfg).train()
        g = torch.Generator().manual_seed(100 + rank)  # different data per rank
        m(torch.randint(0, 18, (2, 16, 16, 4), generator=g))
        counts = m.quantizer.usage_since_restart().clone()
        # a different generator per rank: only the broadcast from rank 0 can make them agree
        n = m.quantizer.restart_dead_codes(generator=torch.Generator().manual_seed(rank))
        torch.save({"n": n, "codebook": m.quantizer.codebook.weight.detach().clone(), "counts": counts},
                   os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_restart_is_identical_on_every_rank(tmp_path):
    mp.start_processes(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    r0 = torch.load(tmp_path / "rank0.pt")
    r1 = torch.load(tmp_path / "rank1.pt")
    assert r0["n"] == r1["n"] > 0
    assert torch.equal(r0["codebook"], r1["codebook"])
    # dead = unused on *both* ranks (all-reduced counts), not on either alone
    dead_both = ((r0["counts"] + r1["counts"]) == 0).sum().item()
    assert r0["n"] == dead_both
