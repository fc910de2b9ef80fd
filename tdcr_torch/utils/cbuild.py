"""Build and load small C kernels at run time (the system C compiler, ``ctypes``).

Used by :mod:`tdcr_torch.robot._fused.native` (FK kernels) and :mod:`tdcr_torch.tasks.geometry` (mesh
queries). A source is compiled with ``$CC``, ``cc``, ``gcc`` or ``clang`` (``-O3 -march=native
-fopenmp``, retried with fewer flags) into ``$TDCR_CACHE_DIR/native`` (default
``~/.cache/tdcr_torch/native``), keyed by a hash of the source, the flags, the compiler and the
CPU, and written atomically (a concurrent or killed build never leaves a partial library).
Built with ``-fopenmp`` in a process that already holds torch's ``libgomp.so.1``, the loader
resolves the same soname to that copy, so the kernels run on torch's OpenMP threads (a separate
thread pool would compete with torch's spinning workers).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["cache_dir", "compiler", "build", "load"]

FLAGS = ["-O3", "-shared", "-fPIC", "-std=c11", "-fno-math-errno"]
# tried in order, the first that builds: 512-bit vectors where the CPU has them (−19 % for the
# Newton step alone on AVX-512, within noise in the whole FK), native ISA, portable ISA, no OpenMP
EXTRA_FLAGS = (["-march=native", "-mprefer-vector-width=512", "-fopenmp"], ["-march=native", "-fopenmp"],
               ["-fopenmp"], [])


def cache_dir() -> Path:
    """Where built libraries live: ``$TDCR_CACHE_DIR/native`` (default ``~/.cache/tdcr_torch/native``)."""
    root = os.environ.get("TDCR_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "tdcr_torch")
    return Path(root) / "native"


def compiler() -> str | None:
    """The C compiler to use (``$CC``, ``cc``, ``gcc``, ``clang``), or ``None``."""
    for c in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def _cpu_id() -> str:
    """What ``-march=native`` depends on: the CPU's model and feature flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(keep)))
    except OSError:
        return platform.processor() or platform.machine()


def _source_bytes(src_path: Path, seen: frozenset = frozenset()) -> bytes:
    """The source and, recursively, the local files it includes (``#include "name"``, beside it):
    what the build's cache key must cover."""
    src = src_path.read_bytes()
    out = [src]
    for line in src.splitlines():
        parts = line.strip().split(b'"')
        if line.lstrip().startswith(b"#include") and len(parts) >= 3:
            inc = src_path.parent / parts[1].decode()
            if inc.exists() and inc not in seen:
                out.append(_source_bytes(inc, seen | {src_path}))
    return b"\0".join(out)


def build(src_path: Path, defines: dict, cc: str | None = None) -> Path:
    """Compile ``src_path`` with ``-D`` ``defines`` unless a cached build exists; returns the
    library's path. Raises ``RuntimeError`` if no compiler or no flag set works."""
    cc = cc or compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc, clang)")
    src_path = Path(src_path)
    src = _source_bytes(src_path)
    dflags = [f"-D{k}={v}" for k, v in sorted(defines.items())]
    tag = "_".join([src_path.stem] + [str(v) for _, v in sorted(defines.items())])
    err = ""
    for extra in EXTRA_FLAGS:
        flags = FLAGS + extra + dflags
        key = hashlib.sha256(b"\0".join([src, " ".join(flags).encode(), cc.encode(), _cpu_id().encode(),
                                         platform.machine().encode()])).hexdigest()[:20]
        out = cache_dir() / f"tdcr_{tag}_{key}.so"
        if out.exists():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
        os.close(fd)
        try:
            res = subprocess.run([cc, *flags, str(src_path), "-o", tmp], capture_output=True, text=True, timeout=120)
            if res.returncode == 0:
                os.replace(tmp, out)
                return out
            err = res.stderr.strip()
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    raise RuntimeError(f"compiling {src_path.name} with {cc} failed: {err[-500:]}")


@functools.lru_cache(maxsize=None)
def _load(src_path: str, defines: tuple) -> ctypes.CDLL:
    return ctypes.CDLL(str(build(Path(src_path), dict(defines))))


@functools.lru_cache(maxsize=None)
def function(src_path: Path, name: str, argtypes: tuple, what: str | None = None):
    """The C function ``name`` of the library built from ``src_path``, with its ``argtypes`` and
    no return value; ``None`` where it cannot be built or lacks it (the caller falls back to its
    torch form). ``what`` names the kernel in a one-time ``RuntimeWarning``; ``None``: silent."""
    import subprocess
    import warnings

    try:
        fn = getattr(load(Path(src_path)), name)
    except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as e:
        if what:
            warnings.warn(f"tdcr_torch: native {what} kernel unavailable ({e}); using torch", RuntimeWarning)
        return None
    fn.argtypes = list(argtypes)
    fn.restype = None
    return fn


def load(src_path: Path, defines: dict | None = None) -> ctypes.CDLL:
    """The loaded library built from ``src_path`` with ``defines`` (built once per process and
    machine, see :func:`build`)."""
    return _load(str(src_path), tuple(sorted((defines or {}).items())))
