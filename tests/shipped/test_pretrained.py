from dataclasses import dataclass

import pytest
import torch

from occtens.pretrained import CheckpointError, load_pretrained_config, load_pretrained_state, save_pretrained


@dataclass
class NetConfig:
    width: int = 4


def _net(cfg):
    torch.manual_seed(0)
    return torch.nn.Linear(cfg.width, 2)


def test_round_trip(tmp_path):
    cfg = NetConfig()
    net = _net(cfg)
    save_pretrained(tmp_path, net, cfg)
    back = load_pretrained_config(tmp_path, NetConfig)
    assert back == cfg
    other = torch.nn.Linear(4, 2)
    load_pretrained_state(tmp_path, other, back)
    assert torch.equal(other.weight, net.weight)


class _Tied(torch.nn.Module):
    """An embedding whose transpose is the output head, as the world model's ``tie_embeddings``."""

    def __init__(self, seed: int):
        super().__init__()
        torch.manual_seed(seed)
        self.emb = torch.nn.Embedding(5, 3)
        self.head = torch.nn.Linear(3, 5, bias=False)
        self.head.weight = self.emb.weight


def test_tied_weights_save_and_load_tied(tmp_path):
    """safetensors refuses shared tensors; the saved folder holds one copy per name and loads tied again."""
    net = _Tied(0)
    save_pretrained(tmp_path, net, NetConfig())
    other = _Tied(1)
    assert not torch.equal(other.emb.weight, net.emb.weight)
    load_pretrained_state(tmp_path, other)
    assert torch.equal(other.emb.weight, net.emb.weight) and other.head.weight is other.emb.weight


def test_refuses_mismatch_and_truncation(tmp_path):
    cfg = NetConfig()
    save_pretrained(tmp_path, _net(cfg), cfg)
    with pytest.raises(CheckpointError, match="differs"):
        load_pretrained_state(tmp_path, torch.nn.Linear(8, 2), NetConfig(width=8))
    w = tmp_path / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-7])
    with pytest.raises(CheckpointError, match="truncated"):
        load_pretrained_state(tmp_path, torch.nn.Linear(4, 2), cfg)
    with pytest.raises(CheckpointError, match="not found"):
        load_pretrained_config(tmp_path / "nope", NetConfig)


def test_config_written_before_a_new_field_loads_with_its_default(tmp_path):
    """A checkpoint saved before a field existed loads (the field at its default) and still refuses real differences."""
    import json

    save_pretrained(tmp_path, _net(NetConfig()), NetConfig())

    @dataclass
    class NetConfigV2:
        width: int = 4
        augment: bool = False  # added later; the default is the old behaviour

    meta = json.loads((tmp_path / "config.json").read_text())
    assert "augment" not in meta["config"]
    cfg = load_pretrained_config(tmp_path, NetConfigV2, kind="NetConfig")
    net = torch.nn.Linear(4, 2)
    load_pretrained_state(tmp_path, net, cfg, kind="NetConfig")
    assert torch.equal(net.weight, _net(NetConfig()).weight)
    with pytest.raises(CheckpointError, match=r"differs .*\['augment'\]"):
        load_pretrained_state(tmp_path, net, NetConfigV2(augment=True), kind="NetConfig")


def test_config_is_tied_to_its_weights(tmp_path):
    """Editing a field that changes no tensor shape is refused by the checksum; a config whose fields
    give other shapes is refused by the strict load even when its checksum is made to match."""
    import json

    from occtens.pretrained import _config_checksum

    cfg = NetConfig()
    save_pretrained(tmp_path, _net(cfg), cfg)
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    edited = dict(saved, config={"width": 8})
    path.write_text(json.dumps(edited))
    with pytest.raises(CheckpointError, match="checksum differs"):
        load_pretrained_config(tmp_path, NetConfig)
    path.write_text(json.dumps(dict(edited, checksum=_config_checksum(edited))))
    with pytest.raises(CheckpointError, match="do not fit the model"):
        load_pretrained_state(tmp_path, _net(NetConfig(width=8)), NetConfig(width=8))


def test_folder_saved_before_the_checksum_loads_with_a_warning(tmp_path):
    import json

    cfg = NetConfig()
    net = _net(cfg)
    save_pretrained(tmp_path, net, cfg)
    meta = json.loads((tmp_path / "config.json").read_text())
    del meta["checksum"]
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="no config checksum"):
        back = load_pretrained_config(tmp_path, NetConfig)
    other = torch.nn.Linear(4, 2)
    with pytest.warns(UserWarning, match="no config checksum"):
        load_pretrained_state(tmp_path, other, back)
    assert torch.equal(other.weight, net.weight)
