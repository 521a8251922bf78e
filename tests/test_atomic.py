"""mde.format.atomic owns atomic writes: files (with or without fsync), symlinks, one temp-name
style, and the stale-temp sweep; the synthetic world's writer and the study's links use it."""

from __future__ import annotations

import errno
import os
import re
import stat
from pathlib import Path

import pytest

from mde.errors import StorageError
from mde.format import atomic
from mde.format.atomic import remove_stale_temps, replace_symlink_atomic, temp_sibling, write_bytes_atomic

STYLE = re.compile(r"\.(?P<name>.+)\.[0-9a-f]{8}\.tmp")


def test_temp_names_are_hidden_siblings_and_fresh(tmp_path):
    a, b = temp_sibling(tmp_path / "x.png"), temp_sibling(tmp_path / "x.png")
    assert a != b and a.parent == tmp_path
    m = STYLE.fullmatch(a.name)
    assert m and m["name"] == "x.png" and not a.match("*.png")


def _spy_fsync(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    return calls


def test_write_fsyncs_by_default_and_not_when_asked(tmp_path, monkeypatch):
    calls = _spy_fsync(monkeypatch)
    write_bytes_atomic(tmp_path / "a", b"1")
    assert len(calls) == 1
    write_bytes_atomic(tmp_path / "b", b"2", fsync=False)
    assert len(calls) == 1
    assert (tmp_path / "a").read_bytes() == b"1" and (tmp_path / "b").read_bytes() == b"2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_mode_private_by_default_umask_applies(tmp_path):
    old = os.umask(0o022)
    try:
        write_bytes_atomic(tmp_path / "private", b"")
        write_bytes_atomic(tmp_path / "shared", b"", mode=0o666)
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "private").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "shared").stat().st_mode) == 0o644


def test_a_taken_temp_name_is_skipped(tmp_path, monkeypatch):
    names = iter(["aaaaaaaa", "aaaaaaaa", "bbbbbbbb"])
    monkeypatch.setattr(atomic.secrets, "token_hex", lambda n: next(names))
    (tmp_path / ".f.aaaaaaaa.tmp").write_bytes(b"someone else's")
    write_bytes_atomic(tmp_path / "f", b"mine")
    assert (tmp_path / "f").read_bytes() == b"mine"
    assert (tmp_path / ".f.aaaaaaaa.tmp").read_bytes() == b"someone else's"


def test_symlink_replace_is_atomic_and_leaves_no_temp(tmp_path):
    (tmp_path / "t1").mkdir()
    (tmp_path / "t2").mkdir()
    link = tmp_path / "latest"
    replace_symlink_atomic(link, "t1")
    assert os.readlink(link) == "t1"
    replace_symlink_atomic(link, "t2")
    assert os.readlink(link) == "t2" and link.resolve() == (tmp_path / "t2").resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "t1", "t2"]


def test_symlink_on_a_full_disk_is_a_storage_error(tmp_path, monkeypatch):
    def full(target, path):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "symlink", full)
    with pytest.raises(StorageError, match="latest"):
        replace_symlink_atomic(tmp_path / "latest", "x")


def test_stale_sweep_takes_temp_files_and_links(tmp_path):
    (tmp_path / "keep.json").write_text("{}")
    f = temp_sibling(tmp_path / "run.json")
    f.write_text("half")
    ln = temp_sibling(tmp_path / "gen1")
    os.symlink("nowhere", ln)
    assert sorted(remove_stale_temps(tmp_path)) == sorted([f, ln])
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]


def test_synthetic_fileio_goes_through_the_owner(tmp_path, monkeypatch):
    from mde.synthetic import fileio

    calls = _spy_fsync(monkeypatch)
    target = tmp_path / "d" / "0000000001.png"
    target.parent.mkdir()
    stale = [target.with_name(f".{target.name}.tmp-424242"),  # mde before the one temp-name style
             target.with_name(f"{target.name}.tmp-7"),  # the core's
             temp_sibling(target)]  # today's
    for s in stale:
        s.write_bytes(b"half")
    fileio.write_atomic(target, b"png")
    assert target.read_bytes() == b"png" and not calls  # no fsync for the regenerable world
    assert [p.name for p in target.parent.iterdir()] == [target.name]
    assert fileio.write_if_changed(target, b"png") is False
    fileio.write_atomic(tmp_path / "new" / "x.npy", b"1")  # makes its directory
    assert (tmp_path / "new" / "x.npy").read_bytes() == b"1"


def test_study_link_replaces_atomically_and_refuses_a_real_file(tmp_path, monkeypatch):
    from mde.study import runner

    seen: list[tuple[Path, str]] = []
    real = atomic.os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (seen.append((Path(a), str(b))), real(a, b))[1])
    (tmp_path / "m1").mkdir()
    (tmp_path / "m2").mkdir()
    link = tmp_path / "run" / "gen0"
    link.parent.mkdir()
    runner._link(link, tmp_path / "m1")
    runner._link(link, tmp_path / "m1")  # unchanged: nothing written
    runner._link(link, tmp_path / "m2")
    assert os.readlink(link) == os.path.join("..", "m2")
    assert len(seen) == 2 and all(STYLE.fullmatch(t.name) and b == str(link) for t, b in seen)
    (tmp_path / "run" / "gen1").write_text("")
    with pytest.raises(FileExistsError):
        runner._link(tmp_path / "run" / "gen1", tmp_path / "m1")
