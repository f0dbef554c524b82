"""Small C kernels for DynamicGlue's CPU inference, built on first use and loaded with ctypes.

Why our own kernels: DynamicGlue's cost on a CPU is not arithmetic but memory traffic. Every
attention layer gathers ``k`` key/value rows per node, and the graph and the head each pass over
``(N, M)`` matrices a few times. PyTorch offers these only as separate operators, each of which
writes a full intermediate (the gathered rows, the products, the ``topk`` candidates, the
transposed copy for column reductions), and no library (PyG, torch-cluster, kornia) has a
fused fixed-degree attention or a one-pass row-and-column top-k for the CPU. The kernels here
do each job in one pass over the data that stays in cache; they compute the same function as the
PyTorch reference they replace (tested to 1e-5), which stays the path on GPU, under autograd,
and wherever no C compiler is found.

Build: ``cc -O3 -march=native -fopenmp -shared`` of the sources in this folder (a second or
two), cached as ``<name>-<hash>.so`` in ``$DG_NATIVE_CACHE`` (default
``~/.cache/dg_plugin/native``). The hash covers the source, the flags, the compiler's version and
the CPU's feature flags, so a cache shared between machines never loads code built for another
CPU. The library is written to a temporary file and renamed into place, so concurrent or
interrupted builds never leave a partial file. ``DG_NATIVE=0`` disables the kernels (the PyTorch
path runs); a failed build warns once and falls back the same way.

Threads: the kernels split their rows with OpenMP (``parallel.h``) and are passed
``torch.get_num_threads()``. They link ``libgomp.so.1``, which the dynamic loader resolves to
the copy PyTorch has already loaded, so they run on PyTorch's own OpenMP threads. That matters
on a small CPU: after a GEMM PyTorch's workers spin for a while waiting for more work, and a
kernel run on a second pool of threads (Python threads, say) had to share the cores with them.
On 2 cores that made the attention kernel 1.9x slower after a GEMM (6.6 instead of 3.5 ms).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Iterator

import torch
from torch import Tensor

SOURCE_DIR = Path(__file__).resolve().parent
FLAGS = ("-O3", "-march=native", "-fopenmp", "-fPIC", "-shared", "-std=c11")

_lock = threading.Lock()
_libraries: dict[str, ctypes.CDLL | None] = {}
_disabled_depth = 0


def enabled() -> bool:
    """Whether native kernels may be used (``DG_NATIVE`` is not ``0``, not inside
    :func:`disabled`)."""
    return _disabled_depth == 0 and os.environ.get("DG_NATIVE", "1") != "0"


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the PyTorch reference paths inside this block (process-wide; for benchmarks and
    tests that compare the two)."""
    global _disabled_depth
    with _lock:
        _disabled_depth += 1
    try:
        yield
    finally:
        with _lock:
            _disabled_depth -= 1


def cache_dir() -> Path:
    """Where built libraries are kept (``$DG_NATIVE_CACHE``, else ``~/.cache/dg_plugin/native``)."""
    configured = os.environ.get("DG_NATIVE_CACHE")
    return Path(configured) if configured else Path.home() / ".cache" / "dg_plugin" / "native"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    import platform
    return platform.processor() + platform.machine()


def _build(name: str) -> Path:
    """Compile ``<name>.c`` (cached); raises ``RuntimeError`` with the compiler output."""
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    source = b"".join(path.read_bytes() for path in
                      [SOURCE_DIR / f"{name}.c", *sorted(SOURCE_DIR.glob("*.h"))])
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True).stdout
    key = hashlib.sha256(b"\0".join([source, " ".join(FLAGS).encode(), version.encode(),
                                     _cpu_flags().encode()])).hexdigest()[:16]
    target = cache_dir() / f"{name}-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{name}-", suffix=".so", dir=target.parent)
    os.close(handle)
    try:
        result = subprocess.run([compiler, *FLAGS, f"-I{SOURCE_DIR}", str(SOURCE_DIR / f"{name}.c"),
                                 "-o", temporary, "-lm"], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {name}.c:\n{result.stderr[-2000:]}")
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return target


def library(name: str) -> ctypes.CDLL | None:
    """The loaded kernel library ``name`` (``dg_plugin/native/<name>.c``), or None when native
    kernels are disabled or cannot be built here (warned once)."""
    if not enabled():
        return None
    with _lock:
        if name not in _libraries:
            try:
                _libraries[name] = ctypes.CDLL(str(_build(name)))
            except (OSError, RuntimeError) as error:
                warnings.warn(f"dg_plugin native kernel {name!r} unavailable, using the PyTorch "
                              f"path: {error}", RuntimeWarning, stacklevel=2)
                _libraries[name] = None
        return _libraries[name]


def usable(*tensors: Tensor | None) -> bool:
    """Whether the native kernels can take these tensors: CPU, float32 (or integer indices),
    contiguous, and no autograd recording."""
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
        return False
    return all(t is None or (t.device.type == "cpu" and t.is_contiguous()
                             and t.dtype in (torch.float32, torch.int64)) for t in tensors)


def pointer(tensor: Tensor | None) -> ctypes.c_void_p:
    """The data pointer of a contiguous tensor (NULL for None)."""
    return ctypes.c_void_p(None if tensor is None else tensor.data_ptr())


def threads() -> ctypes.c_int64:
    """PyTorch's intra-op thread count, as the kernels' ``max_threads`` argument."""
    return ctypes.c_int64(torch.get_num_threads())
