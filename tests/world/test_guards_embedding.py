"""The TENSFormer's fixed embeddings pinned to hand-built references.

The cached-vs-teacher-forced and causality tests compare two paths that read the same
``frame_emb`` / ``time_emb`` buffers, so a wrong scale id, a row/column mix-up, a missing
cell-centre offset or a dropped time embedding passes them. Here the buffers are checked against
the sine-cosine formula written out with :mod:`math` (not :func:`occtens.world.layers.sincos_1d`)
and against properties that need no formula: a token's row and column move separate halves, and
a coarse cell sits at the mean of the fine cells it covers.
"""

from __future__ import annotations

import math

import torch

from occtens.world.model import TENSFormer

from .conftest import random_window, tiny_world_config


def _sincos(p: float, dim: int) -> torch.Tensor:
    """Transformer sine-cosine features of one position, by hand: sin(p w_i) then cos(p w_i),
    w_i = 10000^(-i / (dim / 2))."""
    half = dim // 2
    w = [10000.0 ** (-i / half) for i in range(half)]
    return torch.tensor([math.sin(p * f) for f in w] + [math.cos(p * f) for f in w], dtype=torch.float64)


def _model(tok) -> TENSFormer:
    torch.manual_seed(0)
    return TENSFormer(tiny_world_config(tok)).eval()


def _reference_frame_embedding(cfg) -> torch.Tensor:
    """(N, D): row 0 the pose token (scale id 0, no position); then per scale k = 1..K (id k), row
    major, sincos(k) + [sincos(row centre) | sincos(column centre)] with the centre of cell i of an
    s-grid at (i + 0.5) * S / s on the finest S-grid."""
    D, S = cfg.width, cfg.scales[-1]
    rows = [_sincos(0, D)]
    for k, s in enumerate(cfg.scales, start=1):
        for r in range(s):
            for c in range(s):
                pos = torch.cat([_sincos((r + 0.5) * S / s, D // 2), _sincos((c + 0.5) * S / s, D // 2)])
                rows.append(_sincos(k, D) + pos)
    return torch.stack(rows)


def _scale_rows(cfg, k: int) -> slice:
    """Frame positions of scale k (1-based) with the pose token first."""
    start = 1 + sum(s * s for s in cfg.scales[:k - 1])
    return slice(start, start + cfg.scales[k - 1] ** 2)


def test_frame_embedding_equals_the_hand_built_reference(tiny_tokenizer):
    model = _model(tiny_tokenizer)
    ref = _reference_frame_embedding(model.cfg)
    assert model.frame_emb.shape == ref.shape
    assert (model.frame_emb.double() - ref).abs().max() < 1e-6


def test_pose_row_has_scale_id_zero_and_scale_k_has_id_k(tiny_tokenizer):
    """Item 3: the pose token's row is sincos(0) and nothing else; every token of scale k carries
    sincos(k) (its position part taken off by hand)."""
    model = _model(tiny_tokenizer)
    cfg, D, S = model.cfg, model.cfg.width, model.cfg.scales[-1]
    emb = model.frame_emb.double()
    assert (emb[0] - _sincos(0, D)).abs().max() < 1e-6
    for k, s in enumerate(cfg.scales, start=1):
        rows = emb[_scale_rows(cfg, k)]
        for j in range(s * s):
            r, c = divmod(j, s)
            pos = torch.cat([_sincos((r + 0.5) * S / s, D // 2), _sincos((c + 0.5) * S / s, D // 2)])
            assert (rows[j] - pos - _sincos(k, D)).abs().max() < 1e-6, f"scale {k} token {j}"
    # and the scale ids are told apart: the same place at two scales differs by sincos(k) - sincos(k')
    assert (emb[_scale_rows(cfg, 1)][0] - emb[0]).abs().max() > 0.1


def test_rows_and_columns_move_separate_halves(tiny_tokenizer):
    """Item 4: within one scale, moving a token along its row changes only the column half of the
    position features and moving it down a column only the row half; (r, c) != (c, r)."""
    model = _model(tiny_tokenizer)
    cfg, D = model.cfg, model.cfg.width
    s = cfg.scales[-1]
    emb = model.frame_emb[_scale_rows(cfg, cfg.num_scales)].double().reshape(s, s, D)
    along_row = emb[1, 3] - emb[1, 0]  # same row, another column
    down_col = emb[3, 1] - emb[0, 1]  # same column, another row
    assert along_row[:D // 2].abs().max() < 1e-6 and along_row[D // 2:].abs().max() > 0.1
    assert down_col[D // 2:].abs().max() < 1e-6 and down_col[:D // 2].abs().max() > 0.1
    assert (emb[1, 3] - emb[3, 1]).abs().max() > 0.1


def _decoded_positions(model: TENSFormer, k: int) -> torch.Tensor:
    """(s_k, s_k, 2) (row, column) positions read back from scale k's frame embeddings: the scale
    part sincos(k) taken off by hand, then atan2 of one frequency's (sin, cos) pair, a frequency
    slow enough that no position of the S-grid wraps past pi."""
    cfg, D, S = model.cfg, model.cfg.width, model.cfg.scales[-1]
    half = D // 4  # frequencies per axis
    i = next(i for i in range(half) if S * 10000.0 ** (-i / half) < math.pi)
    f = 10000.0 ** (-i / half)
    s = cfg.scales[k - 1]
    pos = model.frame_emb[_scale_rows(cfg, k)].double() - _sincos(k, D)
    out = []
    for axis in (0, 1):
        part = pos[:, axis * (D // 2):(axis + 1) * (D // 2)]
        out.append(torch.atan2(part[:, i], part[:, half + i]) / f)
    return torch.stack(out, -1).reshape(s, s, 2)


def test_a_coarse_cell_sits_at_the_mean_of_its_fine_cells(tiny_tokenizer):
    """Item 5: positions are cell centres in finest-grid units, so a cell of a coarse scale is at
    the mean of the finest cells it covers (the one cell of scale 1 at the grid's centre S / 2)."""
    model = _model(tiny_tokenizer)
    cfg = model.cfg
    S = cfg.scales[-1]
    fine = _decoded_positions(model, cfg.num_scales)
    assert torch.allclose(fine[2, 1], torch.tensor([2.5, 1.5], dtype=torch.float64), atol=1e-3)
    for k, s in enumerate(cfg.scales[:-1], start=1):
        coarse, f = _decoded_positions(model, k), S // s
        want = fine.reshape(s, f, s, f, 2).mean(dim=(1, 3))
        assert torch.allclose(coarse, want, atol=1e-3), f"scale {k}"
    assert torch.allclose(_decoded_positions(model, 1)[0, 0], torch.tensor([S / 2, S / 2], dtype=torch.float64),
                          atol=1e-3)


def test_stack1_embedding_adds_the_time_embedding(tiny_tokenizer):
    """Item 2: stack 1's input of frame t (window time t0 + t) is token embedding + frame embedding
    + sincos(t0 + t), the same vector at every position of the frame."""
    model = _model(tiny_tokenizer)
    D = model.cfg.width
    occ, pose, _ = random_window(tiny_tokenizer, model, 1, 3, seed=1)
    with torch.no_grad():
        raw = torch.cat([model.embed_pose(pose)[:, :, None], model.tok_emb(occ)], dim=2)
        for t0 in (0, 1):
            time = (model.embed_frames(occ, pose, t0) - raw - model.frame_emb).double()  # (1, 3, N, D)
            for t in range(3):
                want = _sincos(t0 + t, D)
                assert (time[0, t] - want).abs().max() < 1e-5, f"t0={t0}, frame {t}"
