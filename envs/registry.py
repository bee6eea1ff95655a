"""The one registry of environments: registry name -> batched scenario class.

A scenario class (a :class:`envs.scenario.BatchedScenario` subclass) declares everything about
its environment: its name, groups, observation sizes, action counts, state fields, default
episode length, reported group, constructor options, attention ground truth and drawing.
Decorating it with :func:`register_scenario` makes it known to everything else, which reads this
registry and nothing else: :func:`envs.make_env`, :func:`envs.torchrl.make_torchrl_env` (both
backends), :func:`envs.render.render_frame`, :func:`envs.ground_truth.attention_ground_truth`
and the training script (through :func:`scenario_defaults`).

Example:
    >>> from envs.registry import ENV_NAMES, scenario_class, scenario_defaults
    >>> list(ENV_NAMES)
    ['rover_tower', 'treasure_collection', 'grouped_treasure_collection']
    >>> scenario_class("rover_tower").__name__
    'RoverTowerScenario'
    >>> scenario_defaults("treasure_collection")["options"]
    {'n_collectors': 6, 'n_deposits': 2, 'n_treasures': 6}
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Sequence
from types import MappingProxyType
from typing import Any

from .scenario import BatchedScenario

__all__ = [
    "ENV_NAMES",
    "SCENARIOS",
    "register_scenario",
    "scenario_class",
    "scenario_defaults",
    "scenario_options",
    "unregister_scenario",
]

_SCENARIOS: dict[str, type[BatchedScenario]] = {}

#: Registry name -> scenario class, in registration order (read-only: register with
#: :func:`register_scenario`).
SCENARIOS = MappingProxyType(_SCENARIOS)

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class _RegisteredNames(Sequence):
    """The registered names, in registration order, read live from the registry (a tuple-like
    sequence: ``in``, iteration, indexing, ``len``, equality with tuples)."""

    def __len__(self) -> int:
        return len(_SCENARIOS)

    def __getitem__(self, index):
        return tuple(_SCENARIOS)[index]

    def __iter__(self):
        return iter(tuple(_SCENARIOS))

    def __contains__(self, name) -> bool:
        try:
            return name in _SCENARIOS
        except TypeError:  # unhashable
            return False

    def __eq__(self, other) -> bool:
        if isinstance(other, (tuple, _RegisteredNames)):
            return tuple(self) == tuple(other)
        return NotImplemented

    __hash__ = None  # its contents change

    def __repr__(self) -> str:
        return repr(tuple(self))


#: The registered names, live: what :func:`envs.make_env` and the other entry points accept.
ENV_NAMES = _RegisteredNames()


def scenario_class(name: str, *, what: str = "scenario") -> type[BatchedScenario]:
    """The scenario class registered under ``name``.

    Args:
        name: a registry name.

    Keyword Args:
        what: the noun the error message opens with (``"unknown env 'x'; ..."``). Defaults to
            ``"scenario"``.

    Raises:
        ValueError: for an unknown name, listing the valid ones.

    Example:
        >>> scenario_class("simple_spread", what="env")
        Traceback (most recent call last):
        ...
        ValueError: unknown env 'simple_spread'; valid names are ['rover_tower', ...]
    """
    try:
        return _SCENARIOS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown {what} {name!r}; valid names are {list(_SCENARIOS)}") from None


def scenario_options(name: str) -> dict[str, Any]:
    """The constructor options of a registered scenario and their defaults, ``episode_length``
    excepted (the PettingZoo envs call it ``max_cycles``).

    Example:
        >>> scenario_options("grouped_treasure_collection")
        {'n_teams': 2}
    """
    return {
        k: p.default
        for k, p in inspect.signature(scenario_class(name)).parameters.items()
        if k != "episode_length"
    }


def scenario_defaults(name: str) -> dict[str, Any]:
    """What a run of a registered scenario uses unless told otherwise.

    Returns:
        ``{"episode_length": int, "report_group": str, "options": {option: default}}``:
        the default episode length, the group whose mean return the paper reports, and the
        constructor options (as :func:`scenario_options`).

    Example:
        >>> d = scenario_defaults("rover_tower")
        >>> d["episode_length"], d["report_group"], d["options"]
        (25, 'rover', {'n_pairs': 4, 'n_landmarks': None})
    """
    cls = scenario_class(name)
    return {
        "episode_length": cls().episode_length,
        "report_group": cls.report_group,
        "options": scenario_options(name),
    }


def _check_declaration(cls) -> None:
    if not (isinstance(cls, type) and issubclass(cls, BatchedScenario)):
        raise TypeError(f"register_scenario takes a BatchedScenario subclass, got {cls!r}")
    where = f"{cls.__module__}.{cls.__qualname__}"
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"{where}.name must be an identifier-like string (the registry name), got {name!r}"
        )
    params = inspect.signature(cls).parameters
    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    bad = [
        k
        for k, p in params.items()
        if p.kind not in keyword or p.default is inspect.Parameter.empty
    ]
    if bad:
        raise ValueError(
            f"{where}: every constructor option must be a keyword with a default (the defaults "
            f"are the environment's default configuration); {bad} are not"
        )
    if "episode_length" not in params:
        raise ValueError(f"{where}: the constructor must take an episode_length option")
    scenario = cls()
    groups = getattr(scenario, "groups", None)
    for attr in ("agents", "groups", "obs_dims", "n_actions", "episode_length", "state_fields"):
        if getattr(scenario, attr, None) is None:
            raise ValueError(f"{where}: {attr} is not set by __init__")
    if set(scenario.obs_dims) != set(groups) or set(scenario.n_actions) != set(groups):
        raise ValueError(f"{where}: obs_dims and n_actions must have one entry per group")
    if tuple(a for names in groups.values() for a in names) != tuple(scenario.agents):
        raise ValueError(f"{where}: agents must be the groups' agents, in group order")
    if cls.report_group not in groups:
        raise ValueError(
            f"{where}.report_group must name one of its groups {list(groups)}, "
            f"got {cls.report_group!r}"
        )
    drawing = cls.drawing
    if drawing is not None and (not isinstance(drawing, str) or drawing.count(":") != 1):
        raise ValueError(f"{where}.drawing must be None or 'module:function', got {drawing!r}")


def register_scenario(cls: type[BatchedScenario]) -> type[BatchedScenario]:
    """Class decorator: register a scenario under its ``name``, for every entry point at once.

    The class is checked on registration: ``name`` an identifier, every constructor option a
    keyword with a default (``cls()`` is the default configuration) among them
    ``episode_length``, ``report_group`` one of the groups, ``drawing`` ``None`` or
    ``"module:function"``. Registering a class again under a name it already holds (a module
    reload) replaces it; another class under a taken name is refused.

    Returns:
        ``cls`` itself.

    Raises:
        TypeError: ``cls`` is not a :class:`BatchedScenario` subclass.
        ValueError: a declaration is missing or wrong, or the name is taken.

    Example:
        >>> from envs.rover_tower import RoverTowerScenario
        >>> class Renamed(RoverTowerScenario):
        ...     name = "rover_tower_copy"
        >>> register_scenario(Renamed).__name__, "rover_tower_copy" in ENV_NAMES
        ('Renamed', True)
        >>> unregister_scenario("rover_tower_copy").__name__, "rover_tower_copy" in ENV_NAMES
        ('Renamed', False)
    """
    _check_declaration(cls)
    old = _SCENARIOS.get(cls.name)
    if old is not None and (old.__module__, old.__qualname__) != (
        cls.__module__,
        cls.__qualname__,
    ):
        raise ValueError(
            f"scenario name {cls.name!r} is already registered by "
            f"{old.__module__}.{old.__qualname__}; unregister_scenario({cls.name!r}) first"
        )
    _SCENARIOS[cls.name] = cls
    return cls


def unregister_scenario(name: str) -> type[BatchedScenario]:
    """Remove a scenario from the registry and return its class.

    Raises:
        ValueError: for an unknown name, listing the valid ones.
    """
    cls = scenario_class(name)
    del _SCENARIOS[name]
    return cls
