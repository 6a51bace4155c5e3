"""Atomic writes: the file is the old one or the new one, and a killed write's temporary is
cleared when a run resumes."""

import os
import tempfile

import pytest

from rhpc_env.atomic import atomic_save, atomic_write_json, remove_stale_temporaries


def test_failed_save_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "report.json"
    atomic_write_json(target, {"a": 1})

    def broken(tmp):
        with open(tmp, "w") as fh:
            fh.write("{half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_save(target, broken)
    assert target.read_text().strip().startswith("{") and '"a": 1' in target.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_remove_stale_temporaries_only_removes_killed_writes(tmp_path):
    # what a SIGKILL during atomic_save leaves: mkstemp's names, with and without a suffix
    for prefix, suffix in ((".ckpt_000000512.zip.", ".zip"), (".latest.json.", "")):
        fd, _ = tempfile.mkstemp(dir=tmp_path, prefix=prefix, suffix=suffix)
        os.close(fd)
    for keep in (".gitignore", "ckpt_000000256.zip", "latest.json", ".hidden"):
        (tmp_path / keep).write_text("x")
    removed = remove_stale_temporaries(tmp_path)
    assert len(removed) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".gitignore", ".hidden", "ckpt_000000256.zip", "latest.json"]


def test_remove_stale_temporaries_recursive_reaches_subfolders(tmp_path):
    sub = tmp_path / "checkpoints"
    sub.mkdir()
    fd, tmp = tempfile.mkstemp(dir=sub, prefix=".ckpt_000000512.zip.", suffix=".zip")
    os.close(fd)
    (sub / "ckpt_000000256.zip").write_text("x")
    assert remove_stale_temporaries(tmp_path) == []
    assert [p.name for p in remove_stale_temporaries(tmp_path, recursive=True)] == [
        os.path.basename(tmp)]
    assert [p.name for p in sub.iterdir()] == ["ckpt_000000256.zip"]


def test_the_training_writers_are_the_one_atomic_writer_naming_the_file(tmp_path, monkeypatch):
    """rhpc_env.lab.training.writes wraps rhpc_env.atomic (no copy of its own): the same
    temporary-then-replace, an OSError a WriteError naming the file."""
    import errno

    from rhpc_env import atomic
    from rhpc_env.lab.training import WriteError, atomic_write_bytes, atomic_write_json

    atomic_write_json(tmp_path / "a.json", {"a": 1})
    assert (tmp_path / "a.json").read_text() == '{\n  "a": 1\n}\n'
    calls = []
    real = atomic.atomic_save

    def spy(path, save, suffix=""):
        calls.append(path)
        return real(path, save, suffix)

    monkeypatch.setattr(atomic, "atomic_save", spy)
    atomic_write_bytes(tmp_path / "b.bin", b"x")
    assert calls == [tmp_path / "b.bin"]

    def full(path, save, suffix=""):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic, "atomic_save", full)
    with pytest.raises(WriteError, match=f"cannot write {tmp_path / 'c.json'}: No space left"):
        atomic_write_json(tmp_path / "c.json", {})
