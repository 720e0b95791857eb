"""Agents shipped with the package, loadable by name: ``ppo-lstm:paper`` (issue 12).

A shipped agent is a folder ``<root>/<policy>-<name>/`` holding ``model/model.json`` and
``model/model.zip`` in the safe format (:mod:`controllers.ppo.persistence`), e.g.
``controllers/ppo/agents/lstm-paper/``. The root is the package's ``agents`` folder (package
data, pyproject ``[tool.setuptools.package-data]``); the environment variable
``SLEEPCRUISE_AGENTS_DIR``, or :data:`AGENTS_DIR` set by a caller, points it elsewhere.
This module imports neither torch nor stable-baselines3.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from controllers.ppo.config import POLICIES

#: the package's folder of shipped agents (package data)
PACKAGE_AGENTS_DIR = Path(__file__).resolve().parent / "agents"
#: the root searched (None: ``$SLEEPCRUISE_AGENTS_DIR``, else :data:`PACKAGE_AGENTS_DIR`)
AGENTS_DIR: Path | None = None
AGENTS_ENV = "SLEEPCRUISE_AGENTS_DIR"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class ShippedAgent:
    """One shipped agent: ``ppo-<policy>:<name>`` loads the model under ``path``."""

    policy: str
    name: str
    path: Path

    @property
    def spec(self) -> str:
        return f"ppo-{self.policy}:{self.name}"


def agents_root() -> Path:
    """The folder searched for shipped agents (:data:`AGENTS_DIR`, ``$SLEEPCRUISE_AGENTS_DIR``
    or the package's)."""
    if AGENTS_DIR is not None:
        return Path(AGENTS_DIR)
    env = os.environ.get(AGENTS_ENV)
    return Path(env).expanduser() if env else PACKAGE_AGENTS_DIR


def _complete(folder: Path) -> bool:
    model = folder / "model"
    return (model / "model.json").is_file() and (model / "model.zip").is_file()


def shipped_agent(policy: str, name: str) -> Path | None:
    """The folder of the shipped ``policy`` agent ``name`` (``<root>/<policy>-<name>``), or
    None when there is none (a name that is not a plain folder name is never one)."""
    if policy not in POLICIES or not _NAME.match(name):
        return None
    folder = agents_root() / f"{policy}-{name}"
    return folder if _complete(folder) else None


def shipped_agents() -> list[ShippedAgent]:
    """Every complete shipped agent, by policy then name."""
    root = agents_root()
    found = []
    if root.is_dir():
        for folder in sorted(root.iterdir()):
            policy, dash, name = folder.name.partition("-")
            if dash and policy in POLICIES and _NAME.match(name) and _complete(folder):
                found.append(ShippedAgent(policy, name, folder))
    return found


def shipped_names(policy: str | None = None) -> list[str]:
    """Names of the shipped agents (of ``policy``, or all as ``policy-name``)."""
    agents = shipped_agents()
    if policy is None:
        return [f"{a.policy}-{a.name}" for a in agents]
    return [a.name for a in agents if a.policy == policy]
