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


@dataclass
class WithOptional:
    name: str = "x"
    extra: Inner | None = None  # an optional section, absent by default


def test_a_dotted_override_opens_an_absent_optional_section():
    """``extra.width=16`` on a config without ``extra`` gives it one, every other field at its default;
    the whole section can be set or removed at once too."""
    c = apply_overrides(WithOptional(), ["extra.width=16"])
    assert c.extra == Inner(width=16)
    assert apply_overrides(WithOptional(), {"extra": {"scales": [1, 2]}}).extra == Inner(scales=(1, 2))
    assert apply_overrides(c, ["extra=null"]).extra is None
    assert apply_overrides(WithOptional(), ["extra={width: 4}"]).extra == Inner(width=4)
    with pytest.raises(ConfigError, match="unknown key 'depth'"):
        apply_overrides(WithOptional(), ["extra.depth=3"])


def test_an_optional_sections_own_error_is_reported():
    """A bad field inside an ``X | None`` section is named, not hidden behind "fits none of"."""
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['depth'\] for Inner"):
        from_dict(WithOptional, {"extra": {"depth": 3}})
    with pytest.raises(ConfigError, match="extra.width: expected an integer"):
        from_dict(WithOptional, {"extra": {"width": "wide"}})
