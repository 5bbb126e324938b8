"""What each synthetic test seed has served: the registry ``data/seeds.toml``, read and checked.

A synthetic test set (``python -m kipode evaluate --seed S``, :func:`kipode.data.testset.synthetic_test_set`)
is an honest estimate only until something is chosen on it. ``data/seeds.toml`` records, for each seed that
served a choice, its role: ``training``, ``validation``, ``model-selection``, ``tau-selection``; a seed
used for nothing, listed or not, is a ``test`` seed. Headline numbers come from test seeds only;
``evaluate`` writes the role into its JSON and warns when it is not ``test``.

The file's format::

    [seeds.1]
    role = "model-selection"
    served = "what it chose, in a sentence"

Example:
    >>> seed_role(1), seed_role(13), seed_role(123456)
    ('model-selection', 'test', 'test')
    >>> is_test_seed(13)
    True
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

__all__ = ["ROLES", "SeedRegistryError", "registry_path", "load_registry", "seed_role", "seed_served",
           "is_test_seed", "listed_test_seeds"]

#: The roles a seed can have, in the order of how much they spend it.
ROLES = ("training", "validation", "model-selection", "tau-selection", "test")


class SeedRegistryError(ValueError):
    """``data/seeds.toml`` is missing, not TOML, or not of the registry's form (the message says where)."""


def registry_path() -> Path:
    """The registry: ``$KIPODE_SEEDS`` when set, else ``data/seeds.toml`` of the repository."""
    env = os.environ.get("KIPODE_SEEDS")
    return Path(env) if env else Path(__file__).resolve().parent.parent / "data" / "seeds.toml"


def load_registry(path: str | os.PathLike | None = None) -> dict[int, dict[str, str]]:
    """Read and check a registry: ``{seed: {"role": ..., "served": ...}}``.

    Args:
        path: the TOML file (default :func:`registry_path`).

    Raises:
        SeedRegistryError: the file is missing or not TOML, has no ``[seeds]`` table, a key that is
            not a non-negative integer, an entry without ``role`` or with a role not in :data:`ROLES`,
            or an unknown field; the message names the file and the entry.
    """
    return _load(str(Path(path) if path is not None else registry_path()))


@functools.cache
def _load(path: str) -> dict[int, dict[str, str]]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SeedRegistryError(f"{p}: the seed registry is missing (set KIPODE_SEEDS or restore "
                                f"data/seeds.toml)") from None
    except tomllib.TOMLDecodeError as e:
        raise SeedRegistryError(f"{p}: not valid TOML: {e}") from None
    unknown_top = set(raw) - {"seeds"}
    if "seeds" not in raw or not isinstance(raw["seeds"], dict) or unknown_top:
        raise SeedRegistryError(f"{p}: expected one table [seeds] of entries [seeds.<seed>]; found the keys "
                                f"{sorted(raw)}")
    out = {}
    for key, entry in raw["seeds"].items():
        where = f"{p}: [seeds.{key}]"
        if not key.isdigit():
            raise SeedRegistryError(f"{where}: a seed must be a non-negative integer")
        if not isinstance(entry, dict):
            raise SeedRegistryError(f"{where}: expected a table with 'role' and 'served', got {entry!r}")
        extra = set(entry) - {"role", "served"}
        if extra:
            raise SeedRegistryError(f"{where}: unknown fields {sorted(extra)}; the fields are 'role' and "
                                    "'served'")
        role = entry.get("role")
        if role not in ROLES:
            raise SeedRegistryError(f"{where}: role {role!r}; expected one of {', '.join(ROLES)}")
        if not isinstance(entry.get("served", ""), str):
            raise SeedRegistryError(f"{where}: 'served' must be a string")
        out[int(key)] = {"role": role, "served": entry.get("served", "")}
    return out


def seed_role(seed: int, *, path: str | os.PathLike | None = None) -> str:
    """The role of synthetic test seed ``seed``: one of :data:`ROLES` (``"test"`` when not listed)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be a non-negative int, got {seed!r}")
    entry = load_registry(path).get(seed)
    return entry["role"] if entry else "test"


def seed_served(seed: int, *, path: str | os.PathLike | None = None) -> str:
    """What ``seed`` served, as the registry says (``""`` when not listed)."""
    seed_role(seed, path=path)  # checks the seed
    return load_registry(path).get(seed, {}).get("served", "")


def is_test_seed(seed: int, *, path: str | os.PathLike | None = None) -> bool:
    """True when ``seed`` has served no choice (its role is ``"test"``)."""
    return seed_role(seed, path=path) == "test"


def listed_test_seeds(*, path: str | os.PathLike | None = None) -> list[int]:
    """The seeds the registry lists as ``test``, in order."""
    return sorted(s for s, e in load_registry(path).items() if e["role"] == "test")
