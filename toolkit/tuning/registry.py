"""The registry of tuning families: name → :class:`toolkit.tuning.families.Family`.

The built-in families are declared in their modules (:mod:`toolkit.tuning.ppo`,
:mod:`toolkit.tuning.mpc`, :mod:`toolkit.tuning.fixed`), each with its search space beside
its own options, and registered here; tests register their own with :func:`register_family`.
"""

from __future__ import annotations

from toolkit.tuning import fixed, mpc, ppo
from toolkit.tuning.families import Family

_FAMILIES: dict[str, Family] = {}


def register_family(family: Family, *, overwrite: bool = False) -> Family:
    """Add ``family`` to the registry (a name taken is refused unless ``overwrite``)."""
    if family.name in _FAMILIES and not overwrite:
        raise ValueError(f"tuning family {family.name!r} is already registered")
    _FAMILIES[family.name] = family
    return family


def unregister_family(name: str) -> None:
    _FAMILIES.pop(name, None)


def family_names() -> list[str]:
    return list(_FAMILIES)


def get_family(name: str) -> Family:
    """The family called ``name``; an unknown one is one line listing the known ones."""
    try:
        return _FAMILIES[name]
    except KeyError:
        raise ValueError(f"family {name!r}: unknown; allowed: {', '.join(_FAMILIES)}") from None


for _family in (fixed.FAMILY, *mpc.FAMILIES, *ppo.FAMILIES):
    register_family(_family)
