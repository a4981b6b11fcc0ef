import os

import numpy as np
import pytest

from occtens.io import atomic_save_npz, atomic_write, atomic_write_json


def test_atomic_write_replaces_and_keeps_old_on_failure(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_json(p, {"x": 1})
    assert p.read_text().strip() == '{\n "x": 1\n}'

    def boom(f):
        f.write(b"partial")
        raise RuntimeError("crash mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(p, boom)
    assert '"x": 1' in p.read_text()  # the old content survives
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]  # no temp file left behind


def test_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_save_npz(tmp_path / "x.npz", a=np.zeros(3))
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644
    assert np.load(p)["a"].shape == (3,)


def test_read_json_names_the_file(tmp_path):
    from occtens.io import read_json

    p = tmp_path / "x.json"
    p.write_text('{"a": [1, 2]}')
    assert read_json(p, "thing") == {"a": [1, 2]}
    p.write_text("{broken")
    with pytest.raises(ValueError, match=r"x\.json: not a readable thing"):
        read_json(p, "thing")
    with pytest.raises(FileNotFoundError, match=r"nope\.json: thing not found"):
        read_json(tmp_path / "nope.json", "thing", missing=FileNotFoundError)
