"""The C kernel behind ``plants.fir_kernel.BlockedHistory`` for float32 (source: ``plants/csrc/fir_step.c``;
layout, numerics and threads: see there and ``plants.fir_kernel``).

On first use the source is compiled with the system C compiler (``$CC``, else ``cc``, else ``gcc``)
into ``$AVCBENCH_CACHE_DIR``, else ``$XDG_CACHE_HOME/avcbench``, else ``~/.cache/avcbench``, under a
name keyed by a hash of the source, flags and compiler (written to a temporary file and renamed, so
concurrent processes never load a half-written library). It is built as a CPython extension module
when the Python headers are present (a call costs ~0.5 us) and as a plain library for ctypes when
not (~5 us a call on a small VM). ``load()`` returns None, and the callers use numba, when
``AVCBENCH_FIR_KERNEL=numba`` is set, no compiler works, or the CPU lacks AVX2/FMA;
``status()`` says which is in use and why.
"""
from __future__ import annotations

import ctypes
import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sysconfig
from pathlib import Path

from plants.fileio import atomic_path

SOURCE = Path(__file__).resolve().parent / "csrc" / "fir_step.c"
CFLAGS = ("-O3", "-std=gnu11", "-shared", "-fPIC", "-pthread")
ENV_KERNEL = "AVCBENCH_FIR_KERNEL"  # "numba": never use the C kernel
_state: dict = {}


def cache_dir() -> Path:
    """Where the compiled library is kept."""
    if os.environ.get("AVCBENCH_CACHE_DIR"):
        return Path(os.environ["AVCBENCH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "avcbench"


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return cand
    return None


def _python_include() -> str | None:
    inc = sysconfig.get_paths().get("include")
    return inc if inc and (Path(inc) / "Python.h").is_file() else None


def _build(cc: str, flags: tuple[str, ...], tag: str) -> Path:
    """Compile the source with ``flags`` into the cache (once per source, flags and compiler)."""
    src = SOURCE.read_bytes()
    key = hashlib.sha256(src + "\0".join((cc, *flags)).encode()).hexdigest()[:16]
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0] if tag == "ext" else ".so"
    out = cache_dir() / f"fir_step-{tag}-{key}{suffix}"
    if out.is_file():
        return out
    with atomic_path(out) as tmp:   # another process sees no file or the whole file
        proc = subprocess.run([cc, *flags, "-o", str(tmp), str(SOURCE)], capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed: {(proc.stderr.strip().splitlines() or ['?'])[-1][:200]}")
    return out


class _CtypesKernel:
    """The plain-library build behind the extension's interface (``step``, ``set_spin``, ``quiesce``,
    ``stolen``, ``cpu_ok``)."""

    def __init__(self, path: Path):
        lib = ctypes.CDLL(str(path))
        i64, vp = ctypes.c_int64, ctypes.c_void_p
        lib.fir_step_f32.argtypes = [vp, i64, i64, i64, vp, i64, ctypes.c_int, vp, i64, vp, ctypes.c_int, i64, i64,
                                     ctypes.c_int, vp]
        lib.fir_step_f32.restype = i64
        lib.fir_set_spin.argtypes = [i64, i64]
        lib.fir_set_spin.restype = None
        lib.fir_cpu_ok.restype = ctypes.c_int
        lib.fir_quiesce.restype = None
        self._lib = lib

    def step(self, buf_ptr, nblk, rows, p, wt_ptr, k, per_row, drive, batch, out, threads, chunk, pf, rev, tune_ptr):
        for a, n, what in ((drive, 5, "drive"), (out, 4, "out")):
            if a.dtype.char != "f" or not a.flags.c_contiguous or a.size != batch * n:
                raise ValueError(f"fir_step: {what} must be C-contiguous float32 with {batch * n} values")
        return self._lib.fir_step_f32(buf_ptr, nblk, rows, p, wt_ptr, k, per_row, drive.ctypes.data, batch,
                                      out.ctypes.data, threads, chunk, pf, rev, tune_ptr or None)

    def set_spin(self, worker_spin_ns: int, worker_delay_ns: int) -> None:
        self._lib.fir_set_spin(worker_spin_ns, worker_delay_ns)

    def stolen(self) -> int:
        self._lib.fir_stolen.restype = ctypes.c_int64
        return int(self._lib.fir_stolen())

    def quiesce(self) -> None:
        self._lib.fir_quiesce()

    def cpu_ok(self) -> bool:
        return bool(self._lib.fir_cpu_ok())


def _load_ext(path: Path):
    loader = importlib.machinery.ExtensionFileLoader("fir_step_ext", str(path))
    spec = importlib.util.spec_from_file_location("fir_step_ext", str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def load():
    """The kernel (``step(buf_ptr, nblk, rows, p, wt_ptr, k, per_row, drive, batch, out, threads,
    chunk_blocks, prefetch_rows, reverse, tune_ptr)``, ``quiesce()``, ``set_spin``), or None (see the module docstring)."""
    if "kernel" in _state:
        return _state["kernel"]
    kern, how, why = None, None, None
    if os.environ.get(ENV_KERNEL, "").strip().lower() == "numba":
        why = f"{ENV_KERNEL}=numba"
    elif (cc := _compiler()) is None:
        why = "no C compiler (cc, gcc) on PATH"
    else:
        errors = []
        inc = _python_include()
        if inc is not None:
            try:
                kern = _load_ext(_build(cc, CFLAGS + ("-DFIR_PYEXT", f"-I{inc}"), "ext"))
                how = "extension"
            except Exception as exc:  # try the ctypes build next
                errors.append(f"extension: {type(exc).__name__}: {str(exc)[:160]}")
        if kern is None:
            try:
                kern = _CtypesKernel(_build(cc, CFLAGS, "lib"))
                how = "ctypes"
            except Exception as exc:
                errors.append(f"ctypes: {type(exc).__name__}: {str(exc)[:160]}")
        if kern is not None and not kern.cpu_ok():
            kern, how, errors = None, None, ["CPU without AVX2/FMA"]
        why = "; ".join(errors) or None
    _state.update(kernel=kern, how=how, why=why)
    return kern


def status() -> dict:
    """{"c_kernel": "extension" | "ctypes" | None, "c_kernel_unavailable": reason or None}."""
    load()
    return {"c_kernel": _state["how"], "c_kernel_unavailable": _state["why"] if _state["how"] is None else None}
