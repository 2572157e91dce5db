"""atomic_write: the whole new file or the old one, never through a planted link."""

from __future__ import annotations

import errno
import os

import pytest

from gateway._atomic import atomic_write


def test_it_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "stop-1.npz"
    target.write_bytes(b"old")
    with atomic_write(target) as handle:
        handle.write(b"new")
        assert target.read_bytes() == b"old"  # readers see the old file until the rename
    assert target.read_bytes() == b"new"
    assert os.listdir(tmp_path) == ["stop-1.npz"]


def test_a_failure_inside_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "stop-1.npz"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_write(target) as handle:
        handle.write(b"half")
        raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["stop-1.npz"]


def test_links_planted_at_the_old_temporary_name_and_at_the_target_are_not_followed(tmp_path):
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    models = tmp_path / "models"
    models.mkdir()
    (models / "stop-1.npz.tmp").symlink_to(victim)  # the name the gateway used to write
    with atomic_write(models / "stop-1.npz") as handle:
        handle.write(b"model")
    assert (models / "stop-1.npz").read_bytes() == b"model"
    assert victim.read_bytes() == b"precious"

    (models / "stop-2.npz").symlink_to(victim)
    with pytest.raises(OSError, match="is a symbolic link; not replacing it") as caught:
        with atomic_write(models / "stop-2.npz") as handle:
            handle.write(b"model")
    assert caught.value.errno == errno.ELOOP
    assert victim.read_bytes() == b"precious"
    assert (models / "stop-2.npz").is_symlink()
    assert sorted(os.listdir(models)) == ["stop-1.npz", "stop-1.npz.tmp", "stop-2.npz"]


def test_an_own_directory_is_created_and_refused_when_it_is_a_link(tmp_path):
    target = tmp_path / "models" / "cdpr1" / "stop-1.npz"
    with atomic_write(target, own_directory=True) as handle:
        handle.write(b"model")
    assert target.read_bytes() == b"model"

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "models" / "cdpr2").symlink_to(elsewhere)
    with pytest.raises(OSError, match="directory is a symbolic link"):
        with atomic_write(tmp_path / "models" / "cdpr2" / "stop-1.npz",
                          own_directory=True) as handle:
            handle.write(b"model")
    assert os.listdir(elsewhere) == []
    # a directory the user named may be a link (a recording written to a linked folder)
    with atomic_write(tmp_path / "models" / "cdpr2" / "rec.csv") as handle:
        handle.write(b"data")
    assert os.listdir(elsewhere) == ["rec.csv"]
