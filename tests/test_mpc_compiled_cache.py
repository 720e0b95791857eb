"""The CasADi compile cache's key (:mod:`controllers.mpc.compiled_cache`): it changes with the
source of the code that defines and compiles the Functions, so a stale library is never
loaded."""

from __future__ import annotations

import hashlib
from pathlib import Path

from controllers.mpc import casadi_mpc, compiled_cache
from controllers.mpc.compiled_cache import source_digest
from controllers.mpc.model import WristParams, linear_model


def test_digest_follows_the_bytes_of_every_source(tmp_path: Path) -> None:
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    first = source_digest("structure", (a, b))
    assert len(first) == 16 and first == source_digest("structure", (a, b))
    assert source_digest("other structure", (a, b)) != first
    b.write_text("y = 3\n")
    assert source_digest("structure", (a, b)) != first
    # the cache module's own source (code generation, compiler flags) is part of the key
    own = Path(compiled_cache.__file__).read_bytes()
    data = b"structure" + a.read_bytes() + b.read_bytes()
    assert source_digest("structure", (a, b)) == hashlib.sha256(data + own).hexdigest()[:16]


def test_structure_digest_hashes_the_module_that_builds_the_nlp(monkeypatch) -> None:
    seen: list[tuple[Path, ...]] = []

    def spy(structure: str, sources) -> str:
        seen.append(tuple(Path(p) for p in sources))
        return "0" * 16

    monkeypatch.setattr(casadi_mpc, "source_digest", spy)
    model = linear_model(0.1, 0.3, WristParams())
    casadi_mpc._structure_digest(model, ("key",))
    assert seen == [(Path(casadi_mpc.__file__),)]
