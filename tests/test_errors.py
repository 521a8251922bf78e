"""The error hierarchy, the CLI's error boundary, logging and package hygiene (issue 11)."""

from __future__ import annotations

import argparse
import logging
import sys

import pytest

import mde
from mde import errors as E
from mde.cli import build_parser, main, run_command
from mde.log import setup_logging


def test_hierarchy_and_exit_codes():
    codes = {
        E.MdeError: 1, E.InputError: 2, E.ConfigError: 2, E.KittiFormatError: 2, E.ShardError: 2,
        E.VerifyError: 4, E.MissingInputError: 3, E.DependencyError: 3, E.StorageError: 5,
        E.StoragePermissionError: 5, E.RunInterrupted: 130,
    }
    for cls, code in codes.items():
        assert issubclass(cls, E.MdeError) and cls.exit_code == code, cls
        e = cls("x.arrow: broken")
        assert str(e) == "x.arrow: broken"  # the OSError-derived ones too (message only)
    for sub in (E.ConfigError, E.KittiFormatError, E.ShardError, E.VerifyError, E.MissingInputError):
        assert issubclass(sub, E.InputError)
    assert issubclass(E.VerifyError, E.ShardError)
    assert issubclass(E.MissingInputError, FileNotFoundError)
    assert issubclass(E.StorageError, OSError) and issubclass(E.StoragePermissionError, PermissionError)
    # never ValueError, and an interruption is no KeyboardInterrupt the caller might swallow
    assert not issubclass(E.InputError, ValueError)
    assert not issubclass(E.RunInterrupted, KeyboardInterrupt)
    from mde.train.config import ConfigError

    assert ConfigError is E.ConfigError


def _ns() -> argparse.Namespace:
    return argparse.Namespace()


def _raise(exc: BaseException):
    def run(_: argparse.Namespace) -> int:
        raise exc

    return run


def test_run_command_maps_mde_errors_and_lets_bugs_through(capsys):
    setup_logging()
    assert run_command("mde x", lambda a: 0, _ns()) == 0
    for exc, code in ((E.InputError("bad --flag"), 2), (E.MissingInputError("a/b: no such file"), 3),
                      (E.VerifyError("part-00000.arrow: sha256 differs"), 4), (E.StorageError("disk full"), 5),
                      (E.DependencyError("needs torch"), 3)):
        assert run_command("mde x", _raise(exc), _ns()) == code
        assert capsys.readouterr().err == f"mde x: error: {exc}\n"
    assert run_command("mde x", _raise(KeyboardInterrupt()), _ns()) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err
    assert run_command("mde x", _raise(E.RunInterrupted("stopped at step 4; rerun to resume")), _ns()) == 130
    assert capsys.readouterr().err == "mde x: stopped at step 4; rerun to resume\n"
    with pytest.raises(RuntimeError, match="a bug"):
        run_command("mde x", _raise(RuntimeError("a bug")), _ns())


def test_logging_follows_verbosity_and_the_current_stderr(capsys):
    log = logging.getLogger("mde.some.module")
    setup_logging(0)
    log.info("info line")
    log.debug("debug line")
    assert capsys.readouterr().err == "info line\n"
    setup_logging(-1)
    log.info("hidden")
    log.warning("warning line")
    assert capsys.readouterr().err == "warning line\n"
    setup_logging(1)
    log.debug("debug line")
    assert capsys.readouterr().err == "debug line\n"
    mine = [h for h in logging.getLogger("mde").handlers if type(h).__module__ == "mde.log"]
    assert len(mine) == 1  # setup is idempotent
    setup_logging(0)


def test_verbosity_flags_do_not_clash_with_evaluate_quiet():
    a = build_parser().parse_args(["-q", "evaluate", "--quiet", "--predictions", "p.npz"])
    assert a._quiet == 1 and a._verbose == 0 and a.quiet is True
    a = build_parser().parse_args(["-vv", "evaluate", "--predictions", "p.npz"])
    assert a._verbose == 2 and a.quiet is None  # not given: the evaluate config's default (false)


def test_missing_path_exit_code_through_main(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nothing")]) == 3
    assert str(tmp_path / "nothing") in capsys.readouterr().err


def test_version_from_package_metadata():
    from importlib.metadata import version

    assert mde.__version__ == version("mde")


def test_head_channels_follow_timm_rounding():
    torch = pytest.importorskip("torch")
    timm = pytest.importorskip("timm")
    from mde.model.config import VARIANTS
    from mde.model.encoder import EfficientNetEncoder

    # round(1280 · width) to a multiple of 8, as timm sizes the full model's head conv (B0…B7)
    want = [1280, 1280, 1408, 1536, 1792, 2048, 2304, 2560]
    with torch.device("meta"):  # shapes only: no weights are allocated or initialised
        got = [EfficientNetEncoder(VARIANTS[n]) for n in sorted(VARIANTS)]
        full = [timm.create_model(VARIANTS[n].timm_name, pretrained=False).num_features for n in sorted(VARIANTS)]
    assert [e.head_channels for e in got] == [e.conv_head.out_channels for e in got] == full == want


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


@pytest.mark.parametrize("exc,code", [(MemoryError(), 5), (RuntimeError("DefaultCPUAllocator: can't allocate memory"), 5),
                                      (RuntimeError("CUDA out of memory. Tried to allocate 2 GiB"), 5),
                                      (RuntimeError("some other bug"), None)])
def test_out_of_memory_is_exit_5_with_a_hint_and_other_errors_stay_bugs(exc, code, caplog):
    import argparse

    from mde.cli import run_command

    def run(_):
        raise exc

    if code is None:
        with pytest.raises(RuntimeError, match="some other bug"):
            run_command("mde x", run, argparse.Namespace())
        return
    assert run_command("mde x", run, argparse.Namespace()) == code
    assert "out of memory" in caplog.text and "batch_size" in caplog.text


def test_sigterm_stops_any_command_as_ctrl_c_does(monkeypatch, tmp_path, capsys):
    """A command without its own stop-at-a-safe-point (prepare-kitti, make-synthetic...) exits 130
    on SIGTERM, not by the signal; the handler is restored afterwards."""
    import os
    import signal
    import time

    import mde.synthetic.cli as scli

    def slow(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        raise AssertionError("SIGTERM did not stop the command")

    monkeypatch.setattr(scli, "make_synthetic", slow)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["make-synthetic", "--out", str(tmp_path / "w"), "--no-progress"]) == E.EXIT_INTERRUPTED
    assert "rerun the same command" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == before
