"""Atomic file writing: results are written to a temporary file in the same folder, then renamed,
so that a crash or a refused input never leaves a half-written file behind."""
from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from plants.errors import BadInput


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def make_folder(path: str | os.PathLike, option: str) -> Path:
    """Create folder ``path`` (and its parents) for ``option``; a place where no folder can be made (a
    file in the way, a read-only or missing mount) raises ``BadInput`` naming the option and the path."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise BadInput(f"{option} {folder}: cannot create the folder ({exc.filename} is a file)") from None
    except OSError as exc:
        raise BadInput(f"{option} {folder}: cannot create the folder ({_reason(exc)})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise BadInput(f"{option} {folder}: the folder is not writable")
    return folder


def check_writable(path: str | os.PathLike, option: str, folder: bool = False) -> None:
    """Refuse, before any work, a ``path`` that cannot be written: ``BadInput`` naming ``option``.

    ``folder``: ``path`` is a folder to be made (else a file). The nearest existing folder on the way
    is probed with a temporary file, deleted at once, so nothing is left behind and a read-only or
    pseudo file system (where the permission bits say nothing to root) is caught too."""
    target = Path(path)
    if folder and target.exists() and not target.is_dir():
        raise BadInput(f"{option} {target}: exists and is not a folder")
    if not folder and target.is_dir():
        raise BadInput(f"{option} {target}: is a folder, not a file")
    place = target if folder else target.parent
    while not place.exists() and place != place.parent:
        place = place.parent
    if not place.is_dir():
        raise BadInput(f"{option} {target}: cannot write it ({place} is a file, not a folder)")
    try:
        fd, probe = tempfile.mkstemp(prefix=".avcbench-probe.", dir=place)
    except OSError as exc:
        raise BadInput(f"{option} {target}: cannot write in {place} ({_reason(exc)})") from None
    os.close(fd)
    os.unlink(probe)


def _defer_sigint() -> Any:
    """Hold Ctrl-C off: SIGINT's Python handler is swapped for one that only records it. Returns what
    ``_restore_sigint`` needs (``None`` outside the main thread, where no KeyboardInterrupt is raised, or
    where the handler is not Python's and so cannot be put back).

    The signal mask is left alone: a masked SIGINT goes to another thread, and the main thread still
    raises at its next bytecode; and a child process started meanwhile would inherit the mask."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is None:
        return None
    held: list = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    return old, held


def _restore_sigint(state: Any) -> None:
    """Put SIGINT's handler back and deliver a Ctrl-C held off meanwhile (KeyboardInterrupt by default)."""
    import signal

    if state is None:
        return
    old, held = state
    signal.signal(signal.SIGINT, old)   # a Ctrl-C pending at this call still reaches the recorder
    if held:
        if callable(old):
            old(signal.SIGINT, None)
        elif old == signal.SIG_DFL:
            signal.raise_signal(signal.SIGINT)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``, else delete it.

    ``suffix`` defaults to the target's own suffix (numpy appends ``.npz`` when it is missing). A
    target that cannot be written (missing or read-only folder, a file in the way) raises ``BadInput``.
    A Ctrl-C at any point leaves either the old target or the new one, and no temporary file: it is
    held off from the temporary file's creation until the cleanup below can catch it.
    """
    target = Path(path)
    held = _defer_sigint()
    tmp = None
    try:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.",
                                       suffix=suffix if suffix is not None else target.suffix, dir=target.parent)
        except FileExistsError as exc:
            raise BadInput(f"{target}: cannot write it ({exc.filename} is a file, not a folder)") from None
        except OSError as exc:
            raise BadInput(f"{target}: cannot write it ({_reason(exc)})") from None
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
    except BaseException:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        _restore_sigint(held)
        raise
    tmp_path = Path(tmp)
    try:
        _restore_sigint(held)   # a Ctrl-C held off above is raised here, inside the cleanup's reach
        yield tmp_path
        try:
            os.replace(tmp_path, target)
        except OSError as exc:
            raise BadInput(f"{target}: cannot write it ({_reason(exc)})") from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (keys sorted for reproducible files)."""
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=True) + "\n")


def atomic_save_npz(path: str | os.PathLike, **arrays: Any) -> None:
    """Write a compressed ``.npz`` (readable by ``numpy.load``) to ``path`` atomically and
    byte-for-byte reproducibly: members in the given order with a fixed zip timestamp (numpy's own
    ``savez_compressed`` stamps the current time, so regenerated files would always differ)."""
    import zipfile

    import numpy as np

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    atomic_write_bytes(path, buf.getvalue())
