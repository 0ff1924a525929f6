"""coexos_id.fileio: atomic writes keep the old file on failure and get the umask's mode; the TOML
tables are checked against a dataclass (keys, types, choices, bounds), every problem named."""

from __future__ import annotations

import dataclasses
import os
import stat

import pytest

from coexos_id import fileio


def test_write_atomic_replaces_only_on_success_and_uses_the_umask(tmp_path):
    path = tmp_path / "sub" / "f.json"
    old = os.umask(0o027)
    try:
        fileio.write_json_atomic(path, {"a": 1})
        assert stat.S_IMODE(path.stat().st_mode) == 0o640          # what open() would give, not mkstemp's 0600
        assert path.read_text() == '{\n  "a": 1\n}\n'

        def fail(tmp):
            tmp.write_text("half a file")
            raise RuntimeError("disk full")
        with pytest.raises(RuntimeError, match="disk full"):
            fileio.write_atomic(path, fail)
        assert path.read_text() == '{\n  "a": 1\n}\n'                # the old file, untouched
        assert [p.name for p in path.parent.iterdir()] == ["f.json"]   # no temporary left behind
    finally:
        os.umask(old)


def test_write_atomic_keeps_the_suffix_for_writers_that_pick_the_format_from_it(tmp_path):
    seen = []
    fileio.write_atomic(tmp_path / "p.png", lambda tmp: (seen.append(tmp.suffix), tmp.write_bytes(b"x")),
                        suffix=".png")
    assert seen == [".png"] and (tmp_path / "p.png").read_bytes() == b"x"


def test_read_toml_names_the_file(tmp_path):
    with pytest.raises(KeyError, match=r"nope.toml: no such recipe"):
        fileio.read_toml(tmp_path / "nope.toml", "recipe", KeyError)
    bad = tmp_path / "bad.toml"
    bad.write_text("a = = 1\n")
    with pytest.raises(ValueError, match=r"bad.toml: not valid TOML"):
        fileio.read_toml(bad, "recipe")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match=r"bin.toml: not a text file"):
        fileio.read_toml(binary, "recipe")
    with pytest.raises(ValueError, match=r"is a folder"):
        fileio.read_toml(tmp_path, "recipe")


@dataclasses.dataclass(frozen=True)
class Table:
    n: int = dataclasses.field(default=1, metadata={"min": 1})
    x: float = dataclasses.field(default=0.5, metadata={"gt": 0.0, "max": 1.0})
    flag: bool = False
    mode: str = dataclasses.field(default="a", metadata={"choices": ("a", "b")})
    names: tuple[str, ...] = ()
    limit: float | None = None
    pair: tuple[float, float] = dataclasses.field(default=(0.0, 1.0), metadata={"parse": lambda v: _pair(v)})


def _pair(v):
    if not (isinstance(v, list) and len(v) == 2 and v[0] < v[1]):
        raise ValueError(f"expected [lo, hi] with lo < hi, got {v!r}")
    return (float(v[0]), float(v[1]))


def test_check_table_converts_good_values():
    kw, problems = fileio.check_table({"n": 3, "x": 1, "flag": True, "mode": "b", "names": ["p", "q"],
                                       "limit": 2, "pair": [1, 2]}, Table, "t")
    assert problems == []
    assert Table(**kw) == Table(n=3, x=1.0, flag=True, mode="b", names=("p", "q"), limit=2.0, pair=(1.0, 2.0))
    assert isinstance(kw["x"], float) and isinstance(kw["names"], tuple)
    assert fileio.check_table({}, Table, "t") == ({}, [])               # defaults are the dataclass's


@pytest.mark.parametrize("key, value, message", [
    ("n", True, "n: expected an integer, got True"),                # a bool is not an integer
    ("n", 0, "n: 0: must be >= 1"),
    ("x", 0.0, "x: 0.0: must be > 0.0"),
    ("x", 2, "x: 2.0: must be <= 1.0"),
    ("x", float("nan"), "x: expected a finite number"),
    ("x", "1", "x: expected a finite number, got '1'"),
    ("flag", 1, "flag: expected true or false, got 1"),
    ("mode", "c", "mode: 'c': choose one of ['a', 'b']"),
    ("names", "p", "names: expected a list, got 'p'"),
    ("names", ["p", 2], "names: expected a string, got 2"),
    ("limit", "x", "limit: expected a finite number"),
    ("pair", [2, 1], "pair: expected [lo, hi] with lo < hi"),
])
def test_check_table_names_each_bad_value(key, value, message):
    kw, problems = fileio.check_table({key: value}, Table, "tbl")
    assert key not in kw
    assert len(problems) == 1 and problems[0].startswith(f"[tbl] {message}"), problems


def test_check_table_reports_every_problem_at_once():
    kw, problems = fileio.check_table({"n": 0, "mode": "z", "typo": 1, "other": 2}, Table, "fit")
    assert kw == {}
    assert len(problems) == 3
    assert problems[0] == "[fit] unknown key(s) ['other', 'typo']; known: " + str(sorted(f.name for f in dataclasses.fields(Table)))
    assert not fileio.check_table([1, 2], Table, "fit")[0] and fileio.check_table([1, 2], Table, "fit")[1] == [
        "[fit] must be a table"]


@pytest.mark.parametrize("doc, field", [
    ({"a": float("nan")}, "a"), ({"trials": [{"plane_deg": 1.0}, {"plane_deg": float("inf")}]}, "trials[1].plane_deg"),
    ({"x": {"y": [0.0, -float("inf")]}}, "x.y[1]")])
def test_json_writer_refuses_non_finite_numbers_and_keeps_the_old_file(tmp_path, doc, field):
    path = tmp_path / "m.json"
    path.write_text('{"old": 1}\n')
    with pytest.raises(fileio.NonFiniteError, match=rf"{path}: .*non-finite.* {field.replace('[', '.').replace(']', '.')}"):
        fileio.write_json_atomic(path, doc)
    assert path.read_text() == '{"old": 1}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]          # no temporary file left
    with pytest.raises(fileio.NonFiniteError):
        fileio.dumps_json(doc, "metadata")


def test_json_writer_writes_finite_documents_and_nulls_are_a_choice(tmp_path):
    path = fileio.write_json_atomic(tmp_path / "ok.json", {"a": [1, 2.5, None], "b": "x"})
    assert path.read_text().endswith("\n") and '"a"' in path.read_text()
    assert fileio.nulls_for_non_finite({"a": [float("nan"), 1.0]}) == {"a": [None, 1.0]}
