"""Atomic writes: a result file is either the old one or the new one, never half-written, and no
temporary file is left beside it, even when Ctrl-C lands while the temporary file is being made."""
import os
import signal

import pytest

from plants import fileio


def _interrupt_while_making_the_temporary_file(monkeypatch):
    """Deliver SIGINT from inside ``os.chmod`` on the fresh temporary file: the moment between its
    creation and the cleanup's ``try`` where an unguarded writer leaks it."""
    real_chmod = os.chmod

    def chmod_then_sigint(path, mode, *a, **k):
        real_chmod(path, mode, *a, **k)
        signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(fileio.os, "chmod", chmod_then_sigint)


@pytest.fixture
def python_sigint_handler():
    """SIGINT raises KeyboardInterrupt, as in ``avcbench`` itself (the test runner may install its own)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def test_ctrl_c_while_the_temporary_file_is_made_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch,
                                                                                      python_sigint_handler):
    target = tmp_path / "run.pt"
    target.write_bytes(b"old")
    _interrupt_while_making_the_temporary_file(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        fileio.atomic_write_bytes(target, b"new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.pt"]
    assert target.read_bytes() == b"old"


def test_an_interrupted_write_puts_the_ctrl_c_handler_back(tmp_path, monkeypatch, python_sigint_handler):
    """Ctrl-C is held off only while the temporary file is made: afterwards it interrupts again, and the
    signal mask (which child processes inherit) is never touched."""
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, set())
    _interrupt_while_making_the_temporary_file(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        fileio.atomic_write_bytes(tmp_path / "a.json", b"{}")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    monkeypatch.undo()
    fileio.atomic_write_bytes(tmp_path / "b.json", b"{}")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.pthread_sigmask(signal.SIG_BLOCK, set()) == mask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.json"]
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)


def test_a_write_outside_the_main_thread_works_and_leaves_the_handler(tmp_path):
    import threading

    before = signal.getsignal(signal.SIGINT)
    errors = []

    def write():
        try:
            fileio.atomic_write_json(tmp_path / "r.json", {"a": 1})
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    t = threading.Thread(target=write)
    t.start()
    t.join()
    assert errors == [] and (tmp_path / "r.json").read_text() == '{\n  "a": 1\n}\n'
    assert signal.getsignal(signal.SIGINT) is before
