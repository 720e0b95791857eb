"""Numba's on-disk cache of the kernel keyed on every source the compiled loop is built from.

Numba's ``cache=True`` keys each function's cache on its own source file only (a hash of that
file): :func:`envs.kernel.loop.run` holds the steps it calls from the other kernel modules
compiled into its machine code, so after an edit of, say, ``traffic.py`` alone numba would
load a stale ``run``. At import of :mod:`envs.kernel` (before anything compiles),
:func:`key_on_sources` tags the cache index of every kernel function with
:func:`sources_digest`: a SHA-256 of all ``envs/kernel/*.py`` and of the modules whose code or
constants the kernel compiles in (:data:`COMPILED_IN`). An index saved under another digest
reads as empty, so numba recompiles and overwrites it; an unchanged tree loads as before.

Why a tag rather than deleting stale cache files against a stamp file: the tag is written by
numba itself with each index (atomically), so each index entry names exactly the sources its
code was compiled from, also when processes with different sources share a cache (an edit
while a long run goes on); nothing is deleted under a running process and no stamp file can
get out of step. It sets numba's private ``Dispatcher._cache._cache_file._source_stamp``
(numba 0.60–0.68); should that move, caching is switched off for the kernel (still correct:
compiled once per process) with a warning. ``tests/test_kernel_cache.py`` checks that a
callee's edit reaches its caller through the cache and that an unchanged tree loads from it.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType

from numba.core.dispatcher import Dispatcher

KERNEL_DIR = Path(__file__).resolve().parent
ENVS_DIR = KERNEL_DIR.parent

#: Modules outside envs/kernel whose code (inlined kernels) or constants (column indices,
#: fault globals) are compiled into the kernel's machine code.
COMPILED_IN = (
    ENVS_DIR / "faults.py",
    ENVS_DIR / "schema.py",
    ENVS_DIR / "linear.py",
    ENVS_DIR / "vehicle" / "profiles.py",
)


def kernel_sources() -> tuple[Path, ...]:
    """The source files the kernel's compiled code depends on, in a fixed order."""
    return (*sorted(KERNEL_DIR.glob("*.py")), *COMPILED_IN)


def sources_digest(paths: Iterable[Path]) -> str:
    """SHA-256 (hex) of the files' names and contents, in the given order."""
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def dispatchers(modules: Iterable[ModuleType]) -> list[Dispatcher]:
    """The numba functions defined in ``modules`` (not those they import), each once."""
    seen: dict[int, Dispatcher] = {}
    for module in modules:
        for value in vars(module).values():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == module.__name__:
                seen[id(value)] = value
    return list(seen.values())


def key_on_sources(functions: Iterable[Dispatcher], digest: str) -> None:
    """Tag each function's on-disk cache index with ``digest`` beside numba's own stamp of its
    file; call before the functions compile (their caches are read at the first call)."""
    for fn in functions:
        cache = getattr(fn, "_cache", None)
        index = getattr(cache, "_cache_file", None)
        stamp = getattr(index, "_source_stamp", None)
        if index is None or stamp is None:
            if cache is not None and hasattr(cache, "disable"):
                cache.disable()
            warnings.warn(
                f"numba's cache internals moved: {fn.py_func.__qualname__} is not cached on "
                "disk (envs.kernel.cache)",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        index._source_stamp = (stamp, digest)
