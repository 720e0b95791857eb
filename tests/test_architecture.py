"""The package layers only point down, and no module imports a higher one
(docs/architecture.md#package-layers).

Runs import-linter's contracts from ``pyproject.toml``; a future upward import or an import
cycle fails here (and in ``.ci/run``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> subprocess.CompletedProcess[str]:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True)


def test_import_contracts_hold() -> None:
    result = _lint_imports()
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "BROKEN" not in result.stdout
    assert "Contracts: 3 kept, 0 broken." in result.stdout


def test_envs_imports_no_higher_package() -> None:
    higher = ("toolkit", "controllers", "analysis", "paper_repro")
    offenders = []
    for path in (ROOT / "envs").rglob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            words = line.strip().split()
            if len(words) >= 2 and words[0] in ("import", "from"):
                if words[1].split(".")[0] in higher:
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
