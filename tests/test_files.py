"""Atomic writes (``jaxplan.training.files``): a reader sees the old file or the new one, never
half of either, and a failure leaves nothing behind."""

import os

import pytest

from jaxplan.training.files import atomic_folder, atomic_path, atomic_write, is_temporary


def test_atomic_write_replaces_a_file_and_keeps_it_when_a_write_fails(tmp_path, monkeypatch):
    target = tmp_path / "sub" / "f.bin"
    atomic_write(target, b"old")
    atomic_write(target, "new text")
    assert target.read_text() == "new text"

    def broken_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, b"newer")
    assert target.read_text() == "new text"
    assert [p.name for p in target.parent.iterdir()] == ["f.bin"]


def test_atomic_path_keeps_the_suffix_for_writers_that_go_by_it(tmp_path):
    with atomic_path(tmp_path / "maps.npz") as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path and is_temporary(tmp)
        tmp.write_bytes(b"x")
    assert [p.name for p in tmp_path.iterdir()] == ["maps.npz"]
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "maps.npz") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("failed mid-way")
    assert (tmp_path / "maps.npz").read_bytes() == b"x" and len(list(tmp_path.iterdir())) == 1


def test_atomic_folder_swaps_a_whole_folder(tmp_path):
    out = tmp_path / "res"
    with atomic_folder(out) as folder:
        (folder / "a.txt").write_text("first")
    with pytest.raises(RuntimeError), atomic_folder(out) as folder:
        (folder / "b.txt").write_text("half")
        raise RuntimeError("failed mid-way")
    assert [p.name for p in out.iterdir()] == ["a.txt"] and [p.name for p in tmp_path.iterdir()] == ["res"]
    with atomic_folder(out) as folder:
        (folder / "c.txt").write_text("second")
    assert [p.name for p in out.iterdir()] == ["c.txt"]  # replaced as a whole
