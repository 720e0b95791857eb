"""The pytest plugin (sleepcruise.pytest_plugin): a user's test file that uses its fixtures
passes in a subprocess, a broken controller fails with check_controller's message, and the
plugin is registered once whether it is loaded with ``-p``, by its entry point, or both."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "sleepcruise.pytest_plugin"

BROKEN = '''
import sleepcruise


class Reckless(sleepcruise.Controller):
    def act(self, observation, info):
        return 12.5


def test_reckless_keeps_the_contract(sleepcruise_check):
    sleepcruise_check(Reckless)
'''


def declared_entry_points() -> dict[str, str]:
    """pyproject.toml's ``pytest11`` entry points (name → module)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return project["entry-points"]["pytest11"]


def fake_installation(folder: Path) -> Path:
    """A dist-info folder with pyproject.toml's ``pytest11`` entry points (what ``pip
    install`` writes), to be put on PYTHONPATH."""
    dist = folder / "site" / "sleepcruise_plugin_probe-0.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: sleepcruise-plugin-probe\n"
                                   "Version: 0.0\n")
    lines = [f"{name} = {value}" for name, value in declared_entry_points().items()]
    (dist / "entry_points.txt").write_text("[pytest11]\n" + "\n".join(lines) + "\n")
    return dist.parent


def test_the_entry_point_is_named_after_the_module() -> None:
    """``-p MODULE`` registers a plugin under the module's name; an entry point under another
    name (``sleepcruise = ...``) would register the same module a second time, which pytest
    refuses ("Plugin already registered under a different name")."""
    assert declared_entry_points() == {PLUGIN: PLUGIN}


def run_pytest(folder: Path, *args: str, site: Path | None = None, autoload: bool = True
               ) -> subprocess.CompletedProcess[str]:
    """pytest on ``folder`` in a subprocess; ``autoload=False``: no entry-point plugins load
    (``PYTEST_DISABLE_PLUGIN_AUTOLOAD``), as in an environment without the package's."""
    env = dict(os.environ)
    env.pop("PYTEST_DISABLE_PLUGIN_AUTOLOAD", None)
    env.pop("PYTEST_ADDOPTS", None)
    if not autoload:
        env["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"
    paths = [str(ROOT)] + ([str(site)] if site else [])
    env["PYTHONPATH"] = os.pathsep.join(paths + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args, str(folder)],
        cwd=folder, env=env, capture_output=True, text=True, timeout=300,
    )


@pytest.fixture
def user_tests(tmp_path: Path) -> Path:
    folder = tmp_path / "user"
    folder.mkdir()
    shutil.copy(ROOT / "tests" / "plugin_user_example.py", folder / "test_user_controller.py")
    (folder / "test_reckless.py").write_text(BROKEN)
    return folder


def test_a_users_test_file_passes_and_a_broken_controller_fails(user_tests: Path) -> None:
    done = run_pytest(user_tests, "-p", PLUGIN)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out  # 1: some tests failed (not a usage error, 4)
    assert "3 passed" in out and "1 failed" in out, out
    assert "test_reckless.py::test_reckless_keeps_the_contract" in out, out
    assert ("check_controller [levels] failed for Reckless: act() returned level 12.5 at "
            "the env's first observation of trip seed 0") in out, out


def test_the_fixtures_are_missing_without_the_plugin(user_tests: Path) -> None:
    """Installed or not, the fixtures come from the plugin alone: with entry-point plugins
    switched off and no ``-p``, a user's test that asks for one finds none."""
    done = run_pytest(user_tests, "-k", "fixture or short_trip", autoload=False)
    assert "fixture 'sleepcruise_check' not found" in done.stdout, done.stdout


def test_the_entry_point_and_p_register_the_plugin_once(user_tests: Path) -> None:
    """With the entry point installed (a dist-info that declares it, as pip writes), the
    plugin loads by itself, and ``-p sleepcruise.pytest_plugin`` does not register it a second
    time (pytest refuses a plugin registered under two names)."""
    (user_tests / "test_reckless.py").unlink()
    site = fake_installation(user_tests.parent)
    for args in ((), ("-p", PLUGIN)):
        done = run_pytest(user_tests, "-k", "fixture or short_trip", *args, site=site)
        out = done.stdout + done.stderr
        assert done.returncode == 0, (args, out)
        assert "2 passed" in out and "already registered" not in out, (args, out)
