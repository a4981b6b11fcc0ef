"""Scene tokenizer: use-site methods agree with the training pass, gradients, restarts, checkpoints."""

from __future__ import annotations

import json

import pytest
import torch

from occtens.pretrained import CheckpointError
from occtens.tokenizer import (
    LabelRangeError,
    SceneTokenizer,
    TokenizerConfig,
    TokenizerLoss,
    TokenizerLossConfig,
    TokenizerRecipe,
    load_tokenizer,
    save_tokenizer,
)


def small_cfg(**kw) -> TokenizerConfig:
    """A small config, validated (as building a model would)."""
    base = dict(grid_shape=(16, 16, 4), embed_dim=4, channels=(8, 16, 16, 16), head_dim=4, code_dim=8,
                codebook_size=32, scales=(1, 2), phi_count=2)
    base.update(kw)
    cfg = TokenizerConfig(**base)
    cfg.validate()
    return cfg


def labels(B=2, seed=0, shape=(16, 16, 4)):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 18, (B, *shape), generator=g)


@pytest.fixture()
def model():
    torch.manual_seed(0)
    return SceneTokenizer(small_cfg())


def test_indices_to_fhat_equals_forward_fhat(model):
    model.eval()
    x = labels()
    idx = model.encode(x)
    assert [tuple(i.shape) for i in idx] == [(2, 1, 1), (2, 2, 2)]
    with torch.no_grad():
        out = model(x)
        fhat = model.indices_to_fhat(idx)
    assert all(torch.equal(a, b) for a, b in zip(idx, out.indices))
    assert torch.equal(fhat, out.f_hat)
    # decode(f_hat) is what the training pass decodes (the straight-through tensor has f_hat's values)
    torch.testing.assert_close(model.decode(fhat), out.logits)
    lab = model.decode_labels(fhat)
    assert lab.dtype == torch.uint8 and lab.shape == x.shape
    assert torch.equal(lab, out.logits.argmax(1).to(torch.uint8))


def test_teacher_forcing_equals_incremental_steps():
    torch.manual_seed(1)
    m = SceneTokenizer(small_cfg(grid_shape=(32, 32, 4), channels=(8, 8, 8, 8), scales=(1, 2, 3, 4), phi_count=3))
    m.eval()
    x = labels(shape=(32, 32, 4))
    idx = m.encode(x)
    with torch.no_grad():
        tf = m.teacher_forcing_inputs(idx)
        assert tf.shape == (2, 4 + 9 + 16, 8)
        f_hat, blocks = None, []
        for k in range(4):
            f_hat, nxt = m.next_scale_input(k, f_hat, idx[k])
            if k < 3:
                assert nxt.shape == (2, m.scales[k + 1] ** 2, 8)
                blocks.append(nxt)
            else:
                assert nxt is None
        torch.testing.assert_close(torch.cat(blocks, 1), tf, rtol=0, atol=0)
        torch.testing.assert_close(f_hat, m.indices_to_fhat(idx), rtol=0, atol=0)
        # independent definition of block k: area-downsample of sum_{j<k} h_j, row-major flatten
        q = m.quantizer
        acc = sum(q.scale_contribution(j, idx[j]) for j in range(2))
        want = torch.nn.functional.interpolate(acc, size=(3, 3), mode="area").permute(0, 2, 3, 1).reshape(2, 9, 8)
        torch.testing.assert_close(tf[:, 4:13], want)


def test_phi_shared_by_scale_position():
    m = SceneTokenizer(small_cfg(grid_shape=(40, 40, 4), channels=(8, 8, 8, 8), scales=(1, 2, 3, 4, 5), phi_count=4))
    # k/(K-1) = 0, .25, .5, .75, 1 against ticks 1/12, 1/12+(10/12)/3, ... -> nearest tick per scale
    ticks = [1 / 12 + i * (10 / 12) / 3 for i in range(4)]
    want = [min(range(4), key=lambda i: abs(ticks[i] - k / 4)) for k in range(5)]
    assert [m.quantizer.phi_index(k) for k in range(5)] == want
    assert want[0] == 0 and want[-1] == 3


def test_straight_through_gradient_reaches_encoder(model):
    x = labels()
    out = model(x)
    # reconstruction loss alone (no VQ term): the encoder gets gradient only through straight-through
    torch.nn.functional.cross_entropy(out.logits, x).backward()
    g_enc = model.encoder.conv_in.weight.grad
    g_emb = model.class_embed.weight.grad
    assert g_enc is not None and g_enc.abs().sum() > 0
    assert g_emb is not None and g_emb.abs().sum() > 0
    # the codebook is learnt only by the VQ loss, not by the reconstruction loss
    g_code = model.quantizer.codebook.weight.grad
    assert g_code is None or g_code.abs().sum() == 0


def test_quantizer_warmup_mix_blends_values_and_keeps_the_encoder_gradient(model):
    """mix m: the decoder sees (1 - m) F + m f_hat, with d(input)/dF = identity; loss and codes unchanged."""
    x = labels()
    f = model.encode_latent(x).detach()
    q = model.quantizer
    full = q.quantize(f)
    for m in (0.0, 0.25, 1.0):
        fr = f.clone().requires_grad_(True)
        out = q.quantize(fr, m)
        torch.testing.assert_close(out.f_hat_st, (1 - m) * f + m * full.f_hat, rtol=0, atol=1e-6)
        w = torch.randn_like(f)
        (out.f_hat_st * w).sum().backward()
        assert torch.equal(fr.grad, w)  # straight-through at every mix
        assert torch.equal(out.vq_loss, full.vq_loss) and torch.equal(out.f_hat, full.f_hat)
        assert all(torch.equal(a, b) for a, b in zip(out.indices, full.indices))
    # mix 0 through the whole model decodes the encoder's F itself; mix 1 (the default) decodes f_hat
    with torch.no_grad():
        torch.testing.assert_close(model(x, quantizer_mix=0.0).logits, model.decode(f))
        assert torch.equal(model(x, quantizer_mix=1.0).logits, model(x).logits)
    with pytest.raises(ValueError, match="quantizer_mix must be in"):
        q.quantize(f, 1.5)


def test_vq_loss_terms_go_to_the_right_side():
    """d vq / d F = 2 beta (F - f_hat) / n for one scale: the encoder gets the beta-weighted term."""
    torch.manual_seed(2)
    cfg = small_cfg(grid_shape=(8, 8, 4), channels=(8, 8, 8, 8), scales=(1,), beta=0.25)
    m = SceneTokenizer(cfg)
    q = m.quantizer
    f = torch.randn(2, 8, 1, 1, requires_grad=True)
    out = q.quantize(f)
    out.vq_loss.backward()
    torch.testing.assert_close(f.grad, 2 * 0.25 * (f.detach() - out.f_hat) / f.numel())
    # codebook rows chosen get 2 (f_hat - F)/n through the 1-weighted term (Phi on a 1x1 map: centre tap)
    assert q.codebook.weight.grad[out.indices[0].flatten()].abs().sum() > 0


def test_dead_code_restart_revives_unused_codes():
    torch.manual_seed(3)
    m = SceneTokenizer(small_cfg(codebook_size=64))
    m.train()
    m(labels(B=4))  # tiny uniform init: nearly every residual picks the same few codes
    used = (m.quantizer.usage_since_restart() > 0).sum().item()
    assert used < 64
    before = m.quantizer.codebook.weight.detach().clone()
    n = m.quantizer.restart_dead_codes(generator=torch.Generator().manual_seed(0))
    assert n == 64 - used
    after = m.quantizer.codebook.weight.detach()
    moved = (after != before).any(1)
    assert moved.sum().item() == n
    assert m.quantizer.usage_since_restart() is None
    m(labels(B=4, seed=1))
    used_after = (m.quantizer.usage_since_restart() > 0).sum().item()
    assert used_after > used


def test_labels_out_of_range_give_a_clear_error(model):
    x = labels()
    x[0, 0, 0, 0] = 23
    with pytest.raises(LabelRangeError, match="class id 23 outside"):
        model.encode(x)
    with pytest.raises(LabelRangeError, match="class id -1"):
        model(x.clamp(max=17) - (x == 23).long() * 18)
    with pytest.raises(LabelRangeError, match=r"labels must be \(B, 16, 16, 4\)"):
        model.encode(torch.zeros(1, 8, 8, 4, dtype=torch.long))
    with pytest.raises(LabelRangeError, match="integer"):
        model.encode(torch.zeros(1, 16, 16, 4))


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="scales"):
        small_cfg(scales=(1, 3))
    with pytest.raises(ValueError, match="divisible"):
        small_cfg(grid_shape=(20, 20, 4))
    with pytest.raises(ValueError, match="channels"):
        small_cfg(channels=(8, 8))
    with pytest.raises(ValueError, match="quantizer_warmup"):
        TokenizerRecipe(quantizer_warmup=-1).validate()
    with pytest.raises(ValueError, match="restart_min_count"):
        TokenizerRecipe(restart_min_count=0).validate()


def test_save_load_round_trip_and_refusals(tmp_path, model):
    x = labels()
    run = tmp_path / "run"
    save_tokenizer(run, model)
    loaded = load_tokenizer(run)
    assert not loaded.training
    model.eval()
    assert all(torch.equal(a, b) for a, b in zip(model.encode(x), loaded.encode(x)))
    # an expected config that differs is refused, naming the field
    with pytest.raises(CheckpointError, match="codebook_size"):
        load_tokenizer(run, expected_config=small_cfg(codebook_size=16))
    # a config.json edited to another model: the weights no longer fit
    meta = json.loads((run / "config.json").read_text())
    meta["config"]["code_dim"] = 16
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps(meta))
    (bad / "model.safetensors").write_bytes((run / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="checksum differs"):
        load_tokenizer(bad)
    # another kind of model folder
    meta2 = dict(json.loads((run / "config.json").read_text()), kind="TrainConfig")
    (bad / "config.json").write_text(json.dumps(meta2))
    with pytest.raises(CheckpointError, match="expected 'TokenizerConfig'"):
        load_tokenizer(bad)
    # a truncated weights file
    blob = (run / "model.safetensors").read_bytes()
    (run / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_tokenizer(run)


def test_config_json_holds_the_network_only_and_old_ones_with_the_recipe_load(tmp_path, model):
    """config.json lists exactly TokenizerConfig's fields; one written when it also carried the
    training recipe (restart_every, ..., loss) loads, the recipe ignored, the network still checked."""
    import dataclasses

    run = tmp_path / "run"
    save_tokenizer(run, model)
    meta = json.loads((run / "config.json").read_text())
    assert set(meta["config"]) == {f.name for f in dataclasses.fields(TokenizerConfig)}
    assert not {"restart_every", "quantizer_warmup", "augment", "loss", "restart_bank_size"} & set(meta["config"])
    meta["config"].update(restart_every=100, restart_min_count=1, restart_bank_size=4096, quantizer_warmup=400,
                          augment=True, loss={"ce": 10.0, "lovasz": 1.0, "lovasz_voxels": 65536})
    del meta["checksum"]  # such files predate the config checksum too
    (run / "config.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="checksum"):
        old = load_tokenizer(run, expected_config=model.cfg)
    assert old.cfg == model.cfg
    assert all(torch.equal(a, b) for a, b in zip(old.state_dict().values(), model.state_dict().values()))
    with pytest.raises(CheckpointError, match="code_dim"), pytest.warns(UserWarning):
        load_tokenizer(run, expected_config=small_cfg(code_dim=16))
    meta["config"]["no_such_field"] = 1
    (run / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="no_such_field"), pytest.warns(UserWarning):
        load_tokenizer(run)


def test_loss_backward_and_parts(model):
    x = labels()
    out = model(x)
    w = TokenizerLossConfig(ce=3.0, lovasz=0.5, geo_scal=0.2, sem_scal=0.7, vq=2.0)
    total, parts = TokenizerLoss(w, model.cfg.free_index)(out, x)
    assert set(parts) >= {"ce", "lovasz", "geo_scal", "sem_scal", "vq"}
    want = w.ce * parts["ce"] + w.lovasz * parts["lovasz"] + w.geo_scal * parts["geo_scal"] \
        + w.sem_scal * parts["sem_scal"] + w.vq * parts["vq"]
    torch.testing.assert_close(total.detach(), want)
    total.backward()
    assert model.quantizer.codebook.weight.grad.abs().sum() > 0
    assert model.decoder.conv_out.weight.grad.abs().sum() > 0


def test_tracking_state_round_trip_gives_the_same_restart():
    torch.manual_seed(4)
    a = SceneTokenizer(small_cfg(codebook_size=64))
    b = SceneTokenizer(small_cfg(codebook_size=64))
    b.load_state_dict(a.state_dict())
    a.train()
    a(labels(B=2))
    b.quantizer.load_tracking_state(a.quantizer.tracking_state())
    na = a.quantizer.restart_dead_codes(generator=torch.Generator().manual_seed(5))
    nb = b.quantizer.restart_dead_codes(generator=torch.Generator().manual_seed(5))
    assert na == nb > 0
    assert torch.equal(a.quantizer.codebook.weight, b.quantizer.codebook.weight)


def test_light_full_resolution_level():
    from occtens.tokenizer.scene import ResBlock

    full = SceneTokenizer(small_cfg())
    light = SceneTokenizer(small_cfg(full_res_blocks=0, stem_kernel=1))
    assert light.encoder.conv_in.kernel_size == (1, 1) and light.decoder.conv_out.kernel_size == (1, 1)
    count = lambda m: sum(isinstance(x, ResBlock) for x in m.modules())  # noqa: E731
    assert count(full) - count(light) == 2  # one block fewer at full resolution in encoder and decoder
    x = labels()
    out = light(x)
    assert out.logits.shape == (2, 18, 16, 16, 4)


def test_patch_fold_replaces_the_full_resolution_level():
    """patch = 2: no conv at 16 x 16, one stride-2 level fewer, same token maps and logits shapes."""
    cfg = small_cfg(patch=2, channels=(16, 16, 16), stem_kernel=1)
    m = SceneTokenizer(cfg)
    assert m.encoder.conv_in.in_channels == 4 * 4 * 4  # Z * e channels of 2 x 2 columns
    assert m.decoder.conv_out.out_channels == 4 * 4 * 4  # Z * head_dim channels of 2 x 2 columns
    convs = [c for c in m.encoder.modules() if isinstance(c, torch.nn.Conv2d) and c.stride == (2, 2)]
    assert len(convs) == 2  # 8 x 8 -> 4 x 4 -> 2 x 2; the fold did 16 -> 8
    x = labels()
    out = m(x)
    assert out.logits.shape == (2, 18, 16, 16, 4) and [i.shape[1] for i in out.indices] == [1, 2]
    total, parts = TokenizerLoss(TokenizerLossConfig(), cfg.free_index)(out, x)
    # the loss reads logits in patch-major voxel order and reorders the labels to match: the same
    # value as the reference terms on the natural (B, K, X, Y, Z) logits
    from occtens.tokenizer.losses import geo_scal_loss, sem_scal_loss

    nat = out.logits.detach()
    torch.testing.assert_close(parts["ce"], torch.nn.functional.cross_entropy(nat, x))
    torch.testing.assert_close(parts["geo_scal"], geo_scal_loss(nat, x, 17))
    torch.testing.assert_close(parts["sem_scal"], sem_scal_loss(nat, x))
    assert torch.equal(out.predicted_labels(), nat.argmax(1).to(torch.uint8))
    with torch.no_grad():
        assert torch.equal(m.decode_labels(out.f_hat), m.decode(out.f_hat).argmax(1).to(torch.uint8))
    total.backward()
    assert m.class_embed.weight.grad.abs().sum() > 0  # straight through the quantizer to the embedding
    torch.testing.assert_close(m.indices_to_fhat(m.encode(x)), out.f_hat)
    with pytest.raises(ValueError, match="channels"):
        small_cfg(patch=2)  # four widths are one too many once the fold does the first halving
    with pytest.raises(ValueError, match="patch"):
        small_cfg(patch=3, channels=(16, 16, 16))


def test_crash_between_weights_and_config_is_refused(tmp_path, model):
    """save writes weights, then the config vouching for them: new weights + old config must not load."""
    from safetensors.torch import save as st_save

    from occtens.io import atomic_write_bytes

    run = tmp_path / "run"
    save_tokenizer(run, model)
    torch.manual_seed(9)
    other = SceneTokenizer(model.cfg)
    atomic_write_bytes(run / "model.safetensors", st_save({k: v.contiguous() for k, v in other.state_dict().items()}))
    with pytest.raises(CheckpointError, match="checksum"):
        load_tokenizer(run)


def test_free_prior_initialises_the_class_head():
    m = SceneTokenizer(small_cfg(free_prior=0.9))
    p = torch.softmax(m.head.bias.detach(), 0)
    assert p[17].item() == pytest.approx(0.9)
    assert torch.allclose(p[:17], torch.full((17,), 0.1 / 17))
    assert torch.all(SceneTokenizer(small_cfg(free_prior=None)).head.bias.detach() != 0)  # default Linear init


def test_decoder_out_hidden_layer_is_on_the_path():
    """out_hidden > 0: a 1x1 hidden layer feeds the decoder's last conv (and the state dict of
    out_hidden = 0 models, i.e. every earlier checkpoint, keeps its keys)."""
    plain = SceneTokenizer(small_cfg(patch=2, channels=(16, 16, 16), stem_kernel=1))
    assert plain.decoder.hidden is None and not any("hidden" in k for k in plain.state_dict())
    torch.manual_seed(0)
    m = SceneTokenizer(small_cfg(patch=2, channels=(16, 16, 16), stem_kernel=1, out_hidden=12))
    assert m.decoder.hidden.in_channels == 16 and m.decoder.conv_out.in_channels == 12
    x = labels()
    out = m(x)
    assert out.logits.shape == (2, 18, 16, 16, 4)
    TokenizerLoss(TokenizerLossConfig(), m.cfg.free_index)(out, x)[0].backward()
    assert m.decoder.hidden.weight.grad.abs().sum() > 0
    f1, f2 = torch.randn(2, 1, 8, 2, 2).unbind(0)
    with torch.no_grad():
        assert not torch.equal(m.decode(f1), m.decode(f2))
        m.decoder.hidden.weight.zero_()
        m.decoder.hidden.bias.zero_()
        # SiLU(0) = 0: with the hidden layer silenced the logits no longer depend on the latent
        assert torch.equal(m.decode(f1), m.decode(f2))
    with pytest.raises(ValueError, match="out_hidden"):
        small_cfg(out_hidden=-1)


@pytest.mark.parametrize("patch", [1, 2])
def test_encoder_runs_channels_last_and_equals_the_nchw_reference(patch):
    """encode_latent feeds the embedding's channels-last view straight to the convs (no NCHW copy):
    the latent equals the same encoder run on a contiguous NCHW input, built here by hand from the
    embedding, to float32 rounding (the convs' summation order is all that differs)."""
    torch.manual_seed(0)
    cfg = small_cfg(patch=2, channels=(16, 16, 16), stem_kernel=1) if patch == 2 else small_cfg()
    m = SceneTokenizer(cfg).eval()
    x = labels()
    B, X, Y, Z = x.shape
    p = cfg.patch
    with torch.no_grad():
        f = m.encode_latent(x)
        cols = x.reshape(B, X // p, p, Y // p, p, Z).permute(0, 1, 3, 2, 4, 5)  # (B, X/p, Y/p, i, j, Z)
        nchw = m.class_embed(cols.long()).reshape(B, X // p, Y // p, -1).permute(0, 3, 1, 2).contiguous()
        ref = m.encoder(nchw)
    assert f.is_contiguous(memory_format=torch.channels_last) and ref.is_contiguous()
    torch.testing.assert_close(f, ref, rtol=1e-5, atol=1e-5)
