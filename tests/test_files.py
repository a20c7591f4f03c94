"""plants.files (writes whole or not at all, JSON output) and plants.provenance (versions for metadata)."""

import json
import platform

import numpy as np
import pytest

import plants
from plants.files import replacing, write_json, write_text_atomic
from plants.provenance import ABSENT, versions


def test_an_interrupted_write_leaves_the_earlier_file_and_no_temporary(tmp_path):
    path = tmp_path / "out.txt"
    write_text_atomic(path, "first")
    with pytest.raises(KeyboardInterrupt):
        with replacing(path) as tmp:
            tmp.write_text("half")
            assert tmp.name.startswith("out.txt.tmp-") and path.read_text() == "first"
            raise KeyboardInterrupt
    assert path.read_text() == "first" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    with replacing(path) as tmp:
        tmp.write_text("second")
    assert path.read_text() == "second" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_a_folder_is_replaced_whole_and_a_failed_one_removed(tmp_path):
    entry = tmp_path / "entry"
    with pytest.raises(OSError):
        with replacing(entry) as tmp:
            tmp.mkdir()
            (tmp / "part").write_text("x")
            raise OSError("disk full")
    assert list(tmp_path.iterdir()) == []
    with replacing(entry) as tmp:
        tmp.mkdir()
        (tmp / "part").write_text("x")
    assert (entry / "part").read_text() == "x" and list(tmp_path.iterdir()) == [entry]


def test_write_json_converts_numpy_and_formats_as_asked(tmp_path):
    obj = {"b": np.float32(1.5), "a": np.arange(3), "m": [[1.0, None], [2.5, -3e-05]], "flag": np.bool_(True)}
    write_json(tmp_path / "sub" / "plain.json", obj)  # the folder is made
    text = (tmp_path / "sub" / "plain.json").read_text()
    assert json.loads(text) == {"b": 1.5, "a": [0, 1, 2], "m": [[1.0, None], [2.5, -3e-05]], "flag": True}
    assert list(json.loads(text)) == ["b", "a", "m", "flag"] and not text.endswith("\n")
    write_json(tmp_path / "compact.json", obj, compact_lists=True, newline=True)
    text = (tmp_path / "compact.json").read_text()
    assert '"m": [\n  [1.0, null],\n  [2.5, -3e-05]\n ]' in text and '"a": [0, 1, 2]' in text and text.endswith("true\n}\n")
    write_json(tmp_path / "nan.json", {"x": float("nan")})
    assert (tmp_path / "nan.json").read_text() == '{\n "x": NaN\n}'
    with pytest.raises(ValueError):
        write_json(tmp_path / "strict.json", {"x": float("nan")}, allow_nan=False)
    assert not list(tmp_path.glob("strict.json*"))


def test_versions_in_the_order_asked():
    got = versions("plants", "python", "numpy", "no-such-package-here")
    assert list(got) == ["plants", "python", "numpy", "no-such-package-here"]
    assert got["plants"] == plants.__version__ and got["python"] == platform.python_version()
    assert got["numpy"] == np.__version__ and got["no-such-package-here"] == ABSENT
