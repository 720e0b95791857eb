"""Checked before any work: what a comparison needs, refused before the progress bar starts
and before anything is written (``docs/robustness.md``, "Checked before any work").

:func:`preflight` (called by :func:`toolkit.runner.run_comparison` before it creates or locks
its output folder) checks

* the output folder: not a file, not under a file, writable (or creatable in a writable
  folder);
* the files and names the env config gives: the map and route of the first trip are built
  (:func:`envs.sim.scenario.build_scenario`, through :func:`envs.maps.planner.build_route`)
  and the autopilot profile is loaded;
* controller specs that would change meaning once the run creates its folder: a shipped
  agent's name (``ppo-lstm:gen``) that the output folder (``gen``) would make a path;
* the Ray cluster: something answers at the address, and Ray starts.

Each refusal is a :class:`PreflightError` (a ValueError), one line naming the flag or field
(``names`` maps ``out``, ``ray``, ``controllers`` and ``env_config`` to the caller's words,
e.g. the CLI's ``--out``), the value and what is allowed.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path

from envs.config import EnvConfig, make_env_config

#: What the checks call each input when the caller gives no names (the runner's arguments).
DEFAULT_NAMES = {"out": "out_dir", "ray": "ray_address", "controllers": "controllers",
                 "env_config": "env_config"}
#: Seconds to wait for a Ray address to answer before it is refused.
RAY_CONNECT_TIMEOUT_S = 5.0


class PreflightError(ValueError):
    """A run is refused before any work; the message is one line."""


def _line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def folders_created(out: str | Path) -> list[Path]:
    """The folders a run into ``out`` would create: ``out`` and its missing ancestors
    (absolute), deepest last; [] when ``out`` exists."""
    path = Path(out).expanduser().absolute()
    missing = []
    while not path.exists() and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing[::-1]


def check_out_dir(out: str | Path, name: str = "out_dir") -> None:
    """``out`` is a folder that can be written, or can be created in a writable folder."""
    given = str(out)
    path = Path(out).expanduser()
    if path.exists():
        if not path.is_dir():
            raise PreflightError(f"{name} = {given!r}: is a file, not a folder; give a folder "
                                 "(it is created if missing)")
        target = path
    else:
        target = path.absolute().parent
        while not target.exists() and target != target.parent:
            target = target.parent
        if not target.is_dir():
            raise PreflightError(f"{name} = {given!r}: {str(target)!r} is a file, so the folder "
                                 "cannot be created; give a folder path")
    if not os.access(target, os.W_OK | os.X_OK):
        what = "the folder" if target == path else f"its parent {str(target)!r}"
        raise PreflightError(f"{name} = {given!r}: {what} is not writable; give a folder you "
                             "can write to")


def check_trip_inputs(cfg: EnvConfig, setting: int | None, seed: int,
                      name: str = "env_config") -> None:
    """Build what the first trip ``(setting, seed)`` runs on: its map and route (map and route
    files loaded and validated) and the autopilot profile (a name or a profile file)."""
    from envs.sim.scenario import build_scenario
    from envs.vehicle.profiles import get_profile

    try:
        trip_cfg = make_env_config(cfg, traffic__setting_index=setting)
        get_profile(trip_cfg.autopilot.profile)
        build_scenario(trip_cfg, int(seed))
    except (ValueError, OSError, RuntimeError, KeyError) as err:
        raise PreflightError(f"{name}: {_line(err)}") from None


def check_created_paths(controllers: Sequence[str], out: str | Path,
                        names: Mapping[str, str] = DEFAULT_NAMES) -> None:
    """Refuse a ``ppo-*`` spec naming a shipped agent whose name is a folder the run creates
    (``ppo-lstm:gen`` with ``--out gen``): its first trips would load the agent, the later
    ones the output folder."""
    from controllers.ppo.shipped import shipped_agent
    from controllers.registry import parse_spec, split_label

    created = set(folders_created(out))
    if not created:
        return
    for c in controllers:
        spec = split_label(c)[1]
        family, arg, opts = parse_spec(spec)
        value = arg if arg is not None else opts.get("path")
        if not family.startswith("ppo-") or not value:
            continue
        policy = family.removeprefix("ppo-")
        found = shipped_agent(policy, value)
        if found is not None and Path(value).expanduser().absolute() in created:
            raise PreflightError(
                f"{names['controllers']} = {c!r} is ambiguous once {names['out']} = "
                f"{str(out)!r} creates the folder {value!r}: the shipped {policy} agent "
                f"({found}) or that folder; give another {names['out']}, or write "
                f"{family}:{found} for the shipped agent")


def _host_port(address: str) -> tuple[str, int] | None:
    rest = address.removeprefix("ray://")
    host, colon, port = rest.rpartition(":")
    if not colon or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def check_ray(address: str, name: str = "ray_address") -> None:
    """Ray is installed, something answers at ``address`` (HOST:PORT or ray://HOST:PORT;
    ``local`` or ``''`` start a local Ray, ``auto`` finds a running one) and Ray starts."""
    try:
        import ray
    except ImportError:
        raise PreflightError(f"{name} needs Ray, which is not installed: pip install "
                             "'sleepcruise[ray]'") from None
    local = address in ("", "local")
    if not local and address != "auto":
        hp = _host_port(address)
        if hp is None:
            raise PreflightError(f"{name} = {address!r}: not an address; allowed HOST:PORT, "
                                 "ray://HOST:PORT, 'auto' or 'local'")
        try:
            socket.create_connection(hp, timeout=RAY_CONNECT_TIMEOUT_S).close()
        except OSError as err:
            raise PreflightError(
                f"{name} = {address!r}: nothing answers at {hp[0]}:{hp[1]} "
                f"({err.strerror or _line(err)}); start the cluster (`ray start --head`) or "
                "give 'local'") from None
    try:
        ray.init(address=None if local else address, ignore_reinit_error=True)
    except Exception as err:  # Ray raises many kinds (ConnectionError, RuntimeError, …)
        raise PreflightError(f"{name} = {address!r}: Ray did not start ({_line(err)})") from None


def preflight(controllers: Sequence[str], settings: Sequence[int | None], seeds: Sequence[int],
              out: str | Path, cfg: EnvConfig, ray_address: str | None = None,
              names: Mapping[str, str] | None = None) -> None:
    """Every check of this module, cheapest first; nothing is written."""
    names = {**DEFAULT_NAMES, **(names or {})}
    check_out_dir(out, names["out"])
    check_created_paths(controllers, out, names)
    if settings and seeds:
        check_trip_inputs(cfg, settings[0], seeds[0], names["env_config"])
    if ray_address is not None:
        check_ray(ray_address, names["ray"])


__all__ = ["PreflightError", "check_created_paths", "check_out_dir", "check_ray",
           "check_trip_inputs", "folders_created", "preflight"]
