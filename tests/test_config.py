from dataclasses import dataclass, field

import pytest

from occtens.config import ConfigError, apply_overrides, from_dict, load_config, save_config, to_dict


@dataclass
class Inner:
    width: int = 8
    scales: tuple[int, ...] = (1, 2, 4)

    def validate(self):
        if self.width <= 0:
            raise ValueError("width must be positive")


@dataclass
class Outer:
    name: str = "x"
    lr: float = 1e-3
    inner: Inner = field(default_factory=Inner)
    mode: str | None = None


def test_round_trip_and_overrides(tmp_path):
    cfg = Outer()
    assert from_dict(Outer, to_dict(cfg)) == cfg
    c2 = apply_overrides(cfg, ["inner.width=16", "inner.scales=[1, 3]", "lr=2"])
    assert c2.inner.width == 16 and c2.inner.scales == (1, 3) and c2.lr == 2.0
    assert apply_overrides(cfg, {"inner": {"width": 4}}).inner.width == 4
    p = save_config(c2, tmp_path / "config.json")
    assert load_config(Outer, p) == c2


def test_refusals(tmp_path):
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(Outer, {"nme": "y"})
    with pytest.raises(ConfigError, match="inner.width"):
        from_dict(Outer, {"inner": {"width": "wide"}})
    with pytest.raises(ConfigError, match="width must be positive"):
        apply_overrides(Outer(), ["inner.width=0"])
    with pytest.raises(ConfigError, match="unknown key"):
        apply_overrides(Outer(), ["inner.depth=3"])
    p = save_config(Inner(), tmp_path / "c.json")
    with pytest.raises(ConfigError, match="expected 'Outer'"):
        load_config(Outer, p)
