"""The kernel's on-disk numba cache is keyed on all its sources (envs.kernel.cache): a callee's
edit in another file reaches its caller, and an unchanged tree still loads from the cache."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import envs.kernel as K
from envs.kernel import cache, loop, sensing, traffic

REPO = Path(__file__).resolve().parents[1]

CALLEE = """
from numba import njit

@njit(cache=True, _nrt=False)
def value():
    return {value}
"""

CALLER = """
from numba import njit

from pkg.callee import value

@njit(cache=True)
def twice():
    return 2.0 * value()
"""

PACKAGE = """
import os

from pkg import callee, caller

if os.environ.get("KEYED") == "1":
    from envs.kernel.cache import dispatchers, key_on_sources, sources_digest
    from pathlib import Path

    here = Path(__file__).parent
    key_on_sources(
        dispatchers((callee, caller)), sources_digest(sorted(here.glob("*.py")))
    )
"""

PROBE = "from pkg.caller import twice; print(twice(), twice.stats.cache_hits.total())"


def _probe(root: Path, keyed: bool) -> tuple[float, int]:
    env = dict(os.environ, PYTHONPATH=f"{root}{os.pathsep}{REPO}", KEYED="1" if keyed else "0")
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    return float(out[0]), int(out[1])


def _package(root: Path, name: str) -> Path:
    pkg = root / name / "pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent(PACKAGE))
    (pkg / "caller.py").write_text(CALLER)
    (pkg / "callee.py").write_text(CALLEE.format(value="1.0"))
    return pkg


def test_a_callee_edit_reaches_its_caller_through_the_cache(tmp_path):
    # numba alone: the caller's cache (keyed on caller.py only) keeps the old callee
    plain = _package(tmp_path, "plain")
    assert _probe(plain.parent, keyed=False)[0] == 2.0
    (plain / "callee.py").write_text(CALLEE.format(value="5.0"))
    assert _probe(plain.parent, keyed=False)[0] == 2.0, "numba now tracks callees itself"
    # keyed on all sources: the edit is seen, and an unchanged tree loads from the cache
    keyed = _package(tmp_path, "keyed")
    assert _probe(keyed.parent, keyed=True) == (2.0, 0)
    assert _probe(keyed.parent, keyed=True) == (2.0, 1)
    (keyed / "callee.py").write_text(CALLEE.format(value="5.0"))
    assert _probe(keyed.parent, keyed=True) == (10.0, 0)
    assert _probe(keyed.parent, keyed=True) == (10.0, 1)


def test_every_kernel_function_is_keyed_on_all_kernel_sources():
    digest = cache.sources_digest(cache.kernel_sources())
    fns = cache.dispatchers((loop, traffic, sensing))
    assert K.run in fns and K.wrist_axis_step in fns and K.rebuild_order in fns
    for fn in fns:
        stamp = fn._cache._cache_file._source_stamp
        assert isinstance(stamp, tuple) and stamp[1] == digest, fn.py_func.__qualname__


def test_the_digest_covers_every_kernel_module_and_what_it_compiles_in(tmp_path):
    sources = cache.kernel_sources()
    names = {p.relative_to(REPO).as_posix() for p in sources}
    kernel_files = {p.relative_to(REPO).as_posix() for p in (REPO / "envs" / "kernel").glob("*.py")}
    assert kernel_files <= names
    assert {"envs/faults.py", "envs/schema.py", "envs/linear.py"} <= names
    assert all(p.is_file() for p in sources)
    copies = []
    for i, p in enumerate(sources):
        c = tmp_path / f"{i}_{p.name}"
        c.write_bytes(p.read_bytes())
        copies.append(c)
    before = cache.sources_digest(copies)
    with copies[-1].open("a") as f:
        f.write("\n")
    assert cache.sources_digest(copies) != before
