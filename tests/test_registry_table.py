"""The registry's table of built-in families and the rule that no controller module imports
the registry back (:mod:`controllers.families`, :mod:`controllers.seats`)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers import registry, seats
from controllers.base import Controller
from controllers.families import BUILTINS, BY_NAME, LazyFactory, load_factory

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ROOT / "controllers"
REGISTRY = "controllers.registry"

#: a spec per family that builds without a trained model of one's own
SPECS = {
    "actn": "actn:8",
    "rand": "rand:discrete=false",
    "oracle": "oracle:beam=2,levels=3",
    "mpc-osqp": "mpc-osqp:level=5,horizon=4",
    "mpc-casadi": "mpc-casadi:level=5,horizon=4",
    "ppo-lstm": "ppo-lstm:paper",
    "ppo-transformer": "ppo-transformer:paper",
}


def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the constant nodes that are docstrings (they may name the registry)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def registry_imports(source: str) -> list[int]:
    """Line numbers where ``source`` imports :mod:`controllers.registry`: ``import
    controllers.registry``, ``from controllers.registry import …``, ``from controllers import
    registry``, or the module's name as a string outside a docstring (``importlib``,
    ``__import__``, an entry point ``"controllers.registry:…"``)."""
    tree = ast.parse(source)
    docs = _docstrings(tree)
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            if any(a.name == REGISTRY or a.name.startswith(REGISTRY + ".") for a in node.names):
                lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            named = mod == "controllers" and any(a.name == "registry" for a in node.names)
            if named or mod == REGISTRY or mod.startswith(REGISTRY + "."):
                lines.append(node.lineno)
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and id(node) not in docs):
            text = node.value.strip()
            if text == REGISTRY or text.startswith((REGISTRY + ":", REGISTRY + ".")):
                lines.append(node.lineno)
    return lines


def test_the_scan_sees_every_form_of_import() -> None:
    for code in ("import controllers.registry", "from controllers.registry import make",
                 "from controllers import base, registry", "import controllers.registry as r",
                 "import importlib\nimportlib.import_module('controllers.registry')",
                 "def f():\n    from controllers import registry\n",
                 "__import__('controllers.registry')", "EP = 'controllers.registry:make'"):
        assert registry_imports(code), code
    assert not registry_imports('"""Built by :mod:`controllers.registry`."""\nimport os\n')
    assert not registry_imports("from controllers import seats\nimport controllers.families")


def test_no_controller_module_imports_the_registry() -> None:
    offenders = [
        f"{path.relative_to(ROOT)}:{line}"
        for path in sorted(CONTROLLERS.rglob("*.py"))
        if path != CONTROLLERS / "registry.py"
        for line in registry_imports(path.read_text())
    ]
    assert not offenders, f"modules under controllers/ import the registry: {offenders}"


def test_every_family_is_registered_with_its_help() -> None:
    names = registry.available()
    for family in BUILTINS:
        assert names[family.name] == family.help
    assert len(BY_NAME) == len(BUILTINS)  # one row per name


@pytest.mark.parametrize("family", BUILTINS, ids=[f.name for f in BUILTINS])
def test_every_entry_point_loads(family) -> None:
    factory = load_factory(family.entry_point)
    assert callable(factory)
    assert isinstance(registry._REGISTRY[family.name].factory, LazyFactory)


@pytest.mark.parametrize("name", list(SPECS))
def test_every_family_makes_a_controller(name: str) -> None:
    ctrl = registry.make(f"X={SPECS[name]}")
    assert isinstance(ctrl, Controller)
    assert ctrl.spec == SPECS[name] and ctrl.label == "X"
    level = ctrl.act(np.zeros((5, 14)), {}) if name.startswith(("actn", "rand", "mpc")) else 0
    assert 0.0 <= level <= 10.0


def test_ppo_mlp_family_refuses_a_missing_model_by_name() -> None:
    with pytest.raises(FileNotFoundError, match="ppo-mlp:nope"):
        registry.make("ppo-mlp:nope")


def test_seats_build_through_the_registry_once_it_is_loaded() -> None:
    assert seats.names() == list(registry.available())
    assert type(seats.build("mpc-osqp:horizon=4").low_level()).__name__ == "OsqpMPC"


def test_without_the_registry_seats_build_from_the_table() -> None:
    """A process that never imports the registry still checks and builds low-level specs
    (from the table), and listing the families imports neither torch nor CasADi."""
    code = (
        "import sys\n"
        "from controllers.ppo.low_level import check_low_level, make_low_level\n"
        "from controllers import seats\n"
        "assert 'controllers.registry' not in sys.modules\n"
        "assert seats.names() == sorted(n for n in seats.names())\n"
        "assert 'casadi' not in sys.modules\n"
        "assert check_low_level('mpc-osqp:horizon=4') == 'mpc-osqp:horizon=4'\n"
        "print(type(make_low_level('mpc-osqp:horizon=4')).__name__)\n"
        "assert 'controllers.registry' not in sys.modules\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "OsqpMPC"


def test_listing_the_families_imports_no_solver() -> None:
    code = (
        "import sys\n"
        "from controllers import registry\n"
        "registry.available()\n"
        "print(sorted(m for m in ('casadi', 'torch', 'osqp') if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize(("a", "b", "same"), [
    ("actn:2", "BestFixed2-tuned=actn:2", True),  # a label is not the controller
    ("mpc-osqp:level=5,horizon=6", "mpc-osqp:horizon=6,level=5", True),  # option order
    # the tuner's default point: level 5's weights and horizon spelled out
    ("mpc-casadi:level=5", "mpc-casadi:level=5,horizon=5,w_jerk=1,w_wrist=1,w_wake_l1=5,"
                           "w_wake_l2=5,w_soft_l1=20,w_soft_l2=20", True),
    ("mpc-casadi:level=5", "mpc-casadi:level=5,w_jerk=1.5", False),  # another weight
    ("mpc-casadi:level=5", "mpc-casadi:level=4", False),
    ("mpc-casadi:level=5", "mpc-casadi:level=5,horizon=6", False),
    ("mpc-casadi:level=5", "mpc-osqp:level=5", False),  # another MPC, the same options
    ("actn:2", "actn:3", False),
    ("rand", "rand:discrete=true", False),  # no driving config: only the same spec counts
])
def test_same_controller_is_the_same_driving_not_the_same_spelling(a: str, b: str,
                                                                   same: bool) -> None:
    assert registry.same_controller(a, b) is same
    assert registry.same_controller(b, a) is same
