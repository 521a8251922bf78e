"""One run directory, one writer (mde.runlock), and I/O failures as exit 5 (mde.format.atomic).

The lock: a second process on the same output is refused at once, naming the holder; a lock
left by a dead process is taken over with a message. The full disk: one write path per artefact
kind (a manifest, a checkpoint, a pseudo-label shard) fails with ENOSPC; the command exits 5 with
the file named, the previous artefact is intact, and the rerun after "freeing space" finishes.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mde import runlock
from mde.cli import main
from mde.errors import EXIT_BAD_INPUT, EXIT_IO, InputError, StorageError, StoragePermissionError
from mde.format import atomic

ROOT = Path(__file__).resolve().parents[1]

HOLDER = """\
import sys, time
from mde import runlock
runlock.acquire(sys.argv[1], "mde holder-test")
print("held", flush=True)
time.sleep(600)
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(k, None)
    return env


@pytest.fixture
def holder(tmp_path):
    """A live process holding tmp_path/out's lock; yields (out, process)."""
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held", "holder did not start"
        yield out, p
    finally:
        p.kill()
        p.wait()


# --- the module ---------------------------------------------------------------------------------


def test_acquire_writes_the_holder_and_release_leaves_nothing(tmp_path):
    out = tmp_path / "a" / "b"
    lock = runlock.acquire(out, "mde train")
    assert lock is not None and (out / runlock.LOCK_NAME).is_file()
    h = runlock.read_holder(out)
    assert h is not None and h["pid"] == os.getpid() and h["command"] == "mde train" and h["host"] and h["started"] > 0
    # the same process again (iterate driving its own steps): a re-entry, not a deadlock
    assert runlock.acquire(out, "mde pseudo-label") is lock
    lock.release()
    assert (out / runlock.LOCK_NAME).is_file(), "released once of twice: still held"
    lock.release()
    # the lock created a/ and a/b/ and nothing else was written there: both are gone again
    assert not (tmp_path / "a").exists()


def test_release_keeps_what_the_run_wrote(tmp_path):
    out = tmp_path / "o"
    with runlock.hold(out, "mde train"):
        (out / "checkpoint.safetensors").write_bytes(b"x")
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.safetensors"]


def test_a_live_holder_refuses_a_second_process_naming_it(holder):
    out, p = holder
    with pytest.raises(runlock.RunLockedError, match=f"pid {p.pid} on .*mde holder-test, since") as e:
        runlock.acquire(out, "mde train")
    assert isinstance(e.value, InputError) and e.value.exit_code == EXIT_BAD_INPUT
    assert runlock.read_holder(out)["pid"] == p.pid  # the refused process changed nothing


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, caplog):
    out = tmp_path / "out"
    out.mkdir()
    (out / runlock.LOCK_NAME).write_text(json.dumps({"pid": 4194304, "host": "gone-host", "command": "mde iterate",
                                                      "started": 1700000000.0}))
    with caplog.at_level(logging.WARNING, logger="mde.runlock"):
        with runlock.hold(out, "mde iterate"):
            assert runlock.read_holder(out)["pid"] == os.getpid()
    assert "taking over the stale lock of pid 4194304 on gone-host (mde iterate, since" in caplog.text


def test_lock_of_a_killed_process_is_stale(tmp_path, caplog):
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], env=_env(), stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "held"
    p.send_signal(signal.SIGKILL)
    p.wait()
    with caplog.at_level(logging.WARNING, logger="mde.runlock"):
        with runlock.hold(out, "mde train"):
            pass
    assert f"stale lock of pid {p.pid}" in caplog.text


def test_only_rank_0_takes_the_lock_under_torchrun(tmp_path, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert runlock.acquire(tmp_path / "out", "mde train") is None
    assert not (tmp_path / "out").exists()


# --- the commands -------------------------------------------------------------------------------


def _argv(cmd: str, tmp: Path, out: Path) -> list[str]:
    data = tmp / "data"
    for split in ("labeled", "unlabeled", "val"):
        (data / split).mkdir(parents=True, exist_ok=True)
        (data / split / "manifest.json").write_text("{}")  # never read: the lock refuses first
    return {
        "prepare-kitti": ["prepare-kitti", "--raw", str(tmp), "--out", str(out), "--no-progress"],
        "train": ["train", "--data", str(data), "--out", str(out), "--config", "tiny"],
        "pseudo-label": ["pseudo-label", "--teacher", str(tmp / "t.safetensors"), "--data", str(data),
                         "--out", str(out), "--config", "tiny"],
        "iterate": ["iterate", "--data", str(data), "--out", str(out), "--config", "tiny"],
    }[cmd]


@pytest.mark.parametrize("cmd", ["prepare-kitti", "train", "pseudo-label", "iterate"])
def test_second_command_on_the_same_out_exits_2_naming_the_holder(cmd, holder, tmp_path, capsys):
    out, p = holder
    before = sorted(x.name for x in out.iterdir())
    assert main(_argv(cmd, tmp_path, out)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"is in use by pid {p.pid}" in err and "mde holder-test" in err
    assert sorted(x.name for x in out.iterdir()) == before


# --- full disk: the atomic writer -------------------------------------------------------------


class _FullFile:
    """A file object whose writes fail as on a full disk (or with ``code``)."""

    def __init__(self, f, code: int) -> None:
        self._f, self._code = f, code

    def write(self, _data) -> int:
        raise OSError(self._code, os.strerror(self._code))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


def fill_disk(monkeypatch, name: str, *, after: int = 0, code: int = errno.ENOSPC, parent: str | None = None) -> list[str]:
    """Make atomic writes to files called ``name`` (in a directory called ``parent``) fail with
    ``code`` once ``after`` of them succeeded; returns the paths that failed."""
    real = os.fdopen
    seen = [0]
    failed: list[str] = []

    def fdopen(fd, *a, **k):
        f = real(fd, *a, **k)
        target = os.readlink(f"/proc/self/fd/{fd}")
        t = Path(target)
        if t.name.startswith(f".{name}.") and t.name.endswith(".tmp") and parent in (None, t.parent.name):
            seen[0] += 1
            if seen[0] > after:
                failed.append(target)
                return _FullFile(f, code)
        return f

    monkeypatch.setattr(atomic.os, "fdopen", fdopen)
    return failed


@pytest.mark.parametrize("code,cls", [(errno.ENOSPC, StorageError), (errno.EDQUOT, StorageError),
                                      (errno.EROFS, StorageError), (errno.EACCES, StoragePermissionError)])
def test_atomic_write_failure_is_a_storage_error_and_keeps_the_old_file(tmp_path, monkeypatch, code, cls):
    target = tmp_path / "manifest.json"
    atomic.write_json_atomic(target, {"old": 1})
    failed = fill_disk(monkeypatch, "manifest.json", code=code)
    with pytest.raises(cls, match=f"{target}: cannot write") as e:
        atomic.write_json_atomic(target, {"new": 2})
    assert e.value.exit_code == EXIT_IO and e.value.errno == code and isinstance(e.value, OSError)
    assert failed and json.loads(target.read_text()) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]  # the temp file is gone


def test_other_os_errors_stay_bugs(tmp_path):
    assert atomic.storage_error(OSError(errno.EBADF, "bad fd")) is None
    assert atomic.storage_error(ValueError("x")) is None


# --- full disk: one command per artefact kind --------------------------------------------------


def _no_temp(d: Path) -> bool:
    return not [p for p in d.rglob("*") if ".tmp" in p.name]


def test_full_disk_during_prepare_exits_5_and_the_rerun_completes(synthetic_world, tmp_path, monkeypatch, capsys):
    from mde import _native
    from mde.format import Manifest

    world, out = synthetic_world, tmp_path / "out"
    argv = ["prepare-kitti", "--raw", str(world), "--annotated", str(world / "data_depth_annotated"),
            "--train-split", str(world / "splits/train_files.txt"), "--test-split", str(world / "splits/test_files.txt"),
            "--out", str(out), "--image-size", "32x64", "--shard-rows", "2", "--workers", "1", "--skip-missing",
            "--no-progress"]
    failed = fill_disk(monkeypatch, "manifest.json", after=1, parent="unlabeled")  # after one shard
    assert main(argv) == EXIT_IO
    err = capsys.readouterr().err
    assert "manifest.json: cannot write (No space left on device)" in err and "Traceback" not in err
    assert len(failed) == 1
    split = Path(failed[0]).parent
    man = Manifest.read(split)  # the previous manifest, intact: one verified shard, not complete
    assert not man.complete and len(man.shards) == 1
    assert _native.verify_shard(split / man.shards[0].file) == man.shards[0].rows
    assert _no_temp(out)
    assert not (out / runlock.LOCK_NAME).exists()

    monkeypatch.undo()  # space freed
    assert main(argv) == 0
    assert "reused 2 shards" in capsys.readouterr().out  # labeled's one, unlabeled's first
    assert main(["inspect", str(out)]) == 0
    assert _no_temp(out)


torch_needed = pytest.mark.skipif(not __import__("importlib").util.find_spec("torch"), reason="needs torch")

TINY = ["data.input_size=null", "train.epochs=2", "train.steps_per_epoch=3", "data.val_limit=4",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "train.progress=false", "train.log_every=1"]


def _train_argv(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--config", "tiny",
            *sum((["--set", s] for s in TINY), []), *extra]


@torch_needed
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_full_disk_during_a_checkpoint_write_exits_5_and_resume_completes(tiny_data, tmp_path, monkeypatch, capsys):
    from mde.format.checkpoint import load

    out = tmp_path / "t"
    ck = out / "checkpoint.safetensors"
    failed = fill_disk(monkeypatch, ck.name, after=1)  # epoch 1's checkpoint lands, epoch 2's does not
    assert main(_train_argv(tiny_data, out)) == EXIT_IO
    err = capsys.readouterr().err
    assert f"{ck}: cannot write (No space left on device)" in err and "Traceback" not in err
    assert len(failed) == 1
    prev = load(ck)  # epoch 1's checkpoint, whole
    assert prev["epoch"] == 1 and prev["step"] == 3 and not prev.get("complete")
    assert _no_temp(out)

    monkeypatch.undo()
    assert main(_train_argv(tiny_data, out, "--resume")) == 0
    done = load(ck)
    assert done["complete"] and done["step"] == 6 and done["epoch"] == 2


@torch_needed
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_full_disk_during_a_pseudo_label_shard_exits_5_and_the_rerun_resumes(tiny_data, tmp_path, monkeypatch,
                                                                            capsys):
    import mde.pseudo.label as pseudo
    from mde.format import sha256_file
    from mde.train.runtime import Callbacks

    teacher = tmp_path / "teacher"
    assert main(_train_argv(tiny_data, teacher)) == 0
    capsys.readouterr()
    out = tmp_path / "gen1"
    argv = ["pseudo-label", "--teacher", str(teacher / "checkpoint.safetensors"), "--data", str(tiny_data),
            "--out", str(out), "--config", "tiny", "--batch-size", "4", "--shard-rows", "8", "--no-progress"]

    real = pseudo.open_writer
    opened: list[Path] = []

    class FullWriter:
        def __init__(self, w) -> None:
            self._w = w

        def write(self, *a, **k) -> None:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self._w, name)

    def open_writer(path, *a, **k):
        opened.append(path)
        w = real(path, *a, **k)
        return FullWriter(w) if len(opened) == 2 else w  # the second shard meets a full disk

    monkeypatch.setattr(pseudo, "open_writer", open_writer)
    assert main(argv) == EXIT_IO
    err = capsys.readouterr().err
    assert f"{opened[1]}: cannot write (No space left on device)" in err and "Traceback" not in err
    first = opened[0]
    assert first.is_file() and not opened[1].exists() and not (out / "manifest.json").exists()
    sha0 = sha256_file(first)
    assert _no_temp(out)

    monkeypatch.undo()
    seen: list[str] = []
    assert main(argv, callbacks=Callbacks(on_shard_written=lambda path, rank: seen.append(Path(path).name))) == 0
    assert seen == [opened[1].name, "pseudo-00000-of-00001-00002.arrow"]  # the finished shard is kept
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["rows"] == 24 and sha256_file(first) == sha0
    assert main(["inspect", str(out)]) == 0
