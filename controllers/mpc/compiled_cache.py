"""The on-disk cache of compiled CasADi Functions (``mpc-casadi``'s RTI evaluations).

It owns where the libraries live (:func:`cache_dir`), their names (``<tag>_<digest>.so``),
the digest that keys them (:func:`source_digest`: a structure description plus the bytes
of the source files whose code defines the Functions, this module's own included), loading
a cached library without building the CasADi graph (:func:`load_compiled`), and generating C
and compiling it once per digest (:func:`compiled_functions`: CasADi's code generator, the
system C compiler ``$CC``/``gcc``/``cc`` at ``-O1`` in a subprocess, an ``fcntl`` lock so one
process compiles while the others wait, an atomic rename so no reader sees a half-written
library). What the Functions compute is :mod:`controllers.mpc.casadi_mpc`'s.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterable
from pathlib import Path

import casadi as ca


def cache_dir() -> Path:
    """Where compiled CasADi Functions are kept: ``$SLEEPCRUISE_CACHE/casadi`` or
    ``$XDG_CACHE_HOME/sleepcruise/casadi`` (default ``~/.cache/sleepcruise/casadi``)."""
    root = os.environ.get("SLEEPCRUISE_CACHE")
    if root:
        return Path(root) / "casadi"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "sleepcruise" / "casadi"


def source_digest(structure: str, sources: Iterable[Path]) -> str:
    """16 hex digits of SHA-256 over ``structure`` (text describing what is generated) and
    the bytes of each file of ``sources`` and of this module (its code generation and
    compiler flags), as they are: any edit of them keys a new library, so a stale one is
    never loaded (hashing the files takes well under a millisecond, parsing out the NLP code
    with :mod:`inspect` 70 ms)."""
    data = structure.encode()
    for path in (*sources, Path(__file__)):
        data += Path(path).read_bytes()
    return hashlib.sha256(data).hexdigest()[:16]


def load_compiled(names: tuple[str, ...], tag: str, digest: str) -> list[ca.Function] | None:
    """The Functions ``names`` from the cached library ``<tag>_<digest>.so``, or ``None``
    when it is not there yet (:func:`compiled_functions` builds it)."""
    lib = cache_dir() / f"{tag}_{digest}.so"
    if not lib.exists():
        return None
    return [ca.external(n, str(lib)) for n in names]


def compiled_functions(
    fns: dict[str, ca.Function], tag: str, digest: str | None = None
) -> dict[str, ca.Function] | None:
    """``fns`` as one compiled shared library (C from CasADi's code generator, ``cc -O1``),
    loaded with ``ca.external``; the library is cached under :func:`cache_dir` by
    ``digest`` (default: the hash of its source), so it is compiled once per structure and a
    process with a cached one loads it without building the graph (:func:`load_compiled`).
    ``None`` (with a warning) when no C compiler is found or the build fails."""
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        warnings.warn("mpc-casadi: no C compiler found; evaluating in CasADi's VM", stacklevel=2)
        return None
    gen = ca.CodeGenerator(f"{tag}.c", {"with_header": False})
    for f in fns.values():
        gen.add(f)
    src = gen.dump()
    if digest is None:
        digest = hashlib.sha256((src + ca.__version__).encode()).hexdigest()[:16]
    folder = cache_dir()
    lib = folder / f"{tag}_{digest}.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / f"{tag}_{digest}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one process compiles, the others wait for it
            if not lib.exists() and not _compile(cc, src, lib, tag):
                return None
    return {k: ca.external(f.name(), str(lib)) for k, f in fns.items()}


def _compile(cc: str, src: str, lib: Path, tag: str) -> bool:
    """Compile C source ``src`` into the shared library ``lib`` (atomically); False (with a
    warning) when the compiler fails."""
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file = Path(tmp) / f"{tag}.c"
        c_file.write_text(src)
        out = Path(tmp) / lib.name
        cmd = [cc, "-O1", "-fPIC", "-shared", "-o", str(out), str(c_file), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            warnings.warn(
                f"mpc-casadi: compiling the RTI Functions failed ({done.stderr[:200]}); "
                "evaluating in CasADi's VM",
                stacklevel=3,
            )
            return False
        os.replace(out, lib)  # atomic: readers never see a half-written library
    return True
