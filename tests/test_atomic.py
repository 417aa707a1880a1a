"""edge.atomic: a reader sees a path's old content or the whole new one, never a part."""
from __future__ import annotations

import multiprocessing as mp

import pytest

from edge.atomic import atomic_open, atomic_write

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "state.json"
    atomic_write(path, "old")
    with pytest.raises(RuntimeError, match="stopped"):
        with atomic_open(path) as f:
            f.write(b"half of the new")
            raise RuntimeError("stopped")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]
    atomic_write(path, b"\x00new", fsync=True)
    assert path.read_bytes() == b"\x00new" and sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def _writer(path: str, byte: int, rounds: int) -> None:
    for _ in range(rounds):
        atomic_write(path, bytes([byte]) * 200_000, unique=True)


def test_writers_in_several_processes_each_rename_a_whole_file(tmp_path):
    path = tmp_path / "cache.npy"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(str(path), b, 40)) for b in (1, 2, 3)]
    for p in procs:
        p.start()
    seen = set()
    while any(p.is_alive() for p in procs):
        if path.exists():
            data = path.read_bytes()
            assert len(data) == 200_000 and len(set(data)) == 1, "a reader saw a mixed or partial file"
            seen.add(data[0])
    for p in procs:
        p.join()
        assert p.exitcode == 0
    assert path.read_bytes() in {bytes([b]) * 200_000 for b in (1, 2, 3)}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.npy"]
    assert seen  # the reader did overlap the writers
