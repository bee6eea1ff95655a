"""Hydra's basic sweeper over a union of grids: ``hydra/sweeper=grids``.

Hydra's basic sweeper runs one grid, the product of its ``params``. A comparison whose
environments run different arms, seeds or budgets is no single product; here ``params`` may
be a list of grids, and the sweep's jobs are each grid's product in turn (jobs that two grids
share run once)::

    hydra:
      sweeper:
        params:
          - {task: rover_tower, arm: "softmax,sparsemax-g0.1", seed: "0,1,2"}
          - {task: treasure_collection, arm: softmax, seed: "range(5)"}

Overrides on the command line narrow a sweep: where a grid sets the key, the grid keeps only
the values the command line gives (a grid left without any is dropped), so
``task=rover_tower seed=0`` runs the first seed of that grid alone; a key no grid sets is
added to every job (``experiment.episodes=20000`` extends every run's budget). A mapping as
``params`` is one grid, with the same rule. :func:`grid_jobs` is the expansion, for the
sweeper and for anyone who checks a sweep's jobs before it starts (``train.py``).

The module lives in the ``hydra_plugins`` namespace, where Hydra looks for plugins; it is
found from the repository's root (``train.py``'s folder, the tests' path). No ``from __future__
import annotations`` here: Hydra's plugin scan runs the module before it enters
``sys.modules``, where ``dataclass`` would look string annotations up.
"""

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Optional

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = ["GridsSweeper", "GridsSweeperConf", "grid_jobs", "grids_of"]


@dataclass
class GridsSweeperConf:
    """Schema of ``hydra.sweeper`` for ``hydra/sweeper=grids``."""

    _target_: str = "hydra_plugins.maac_grids_sweeper.grids_sweeper.GridsSweeper"
    # Jobs handed to the launcher at once; null (or -1): all of them.
    max_batch_size: Optional[int] = None
    # One grid (key -> value or sweep, as Hydra's basic sweeper takes), or a list of them.
    params: Any = None


ConfigStore.instance().store(
    group="hydra/sweeper", name="grids", node=GridsSweeperConf, provider="torchrl_sparse_attn"
)


def grids_of(params: Any) -> list[dict[str, str]]:
    """The grids of ``hydra.sweeper.params``: a mapping is one grid, a list is several.

    Raises:
        HydraException: ``params`` or one of its grids is not a mapping of key -> value.
    """
    if params is None:
        return [{}]
    if isinstance(params, (DictConfig, ListConfig)):
        params = OmegaConf.to_container(params, resolve=True)
    grids = [params] if isinstance(params, Mapping) else params
    if not isinstance(grids, Sequence) or isinstance(grids, str):
        raise HydraException(
            f"hydra.sweeper.params={params!r}: expected a mapping of key -> value or sweep, "
            "or a list of them (the grids)"
        )
    for number, grid in enumerate(grids):
        if not isinstance(grid, Mapping):
            raise HydraException(
                f"hydra.sweeper.params[{number}]={grid!r}: expected a mapping of key -> value "
                "or sweep"
            )
    return [{str(k): _as_value(v) for k, v in grid.items()} for grid in grids]


def _as_value(value: Any) -> str:
    # YAML gives numbers and booleans their types; an override's value is text
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def _values(override: Override) -> list[str]:
    """An override as the ``key=value`` lines of its jobs (one unless it is a sweep)."""
    key = override.get_key_element()
    if not override.is_sweep_override():
        return [f"{key}={override.get_value_element_as_str()}"]
    if not override.is_discrete_sweep():
        raise HydraException(
            f"{override.input_line}: a grid takes lists and ranges of values, not "
            f"{override.value_type.name}"
        )
    return [f"{key}={value}" for value in override.sweep_string_iterator()]


def _value_part(line: str) -> str:
    return line.split("=", 1)[1]


def grid_jobs(
    grids: Sequence[Mapping[str, str]],
    overrides: Sequence[Override],
    parser: OverridesParser | None = None,
) -> list[list[str]]:
    """The jobs of a sweep over ``grids`` narrowed by ``overrides`` (the command line's).

    Args:
        grids: key -> value or sweep (``"0,1,2"``, ``"range(5)"``), one mapping per grid.
        overrides: the command line's overrides, parsed.
        parser: parses the grids' values (one with the config loader reads ``glob``).

    Returns:
        Each job's overrides, grid by grid, each grid's product with its first key slowest;
        a job that two grids share only once.

    Raises:
        HydraException: the overrides leave no job.
    """
    parser = parser or OverridesParser.create()
    given = {o.key_or_group: _values(o) for o in overrides}
    jobs: list[list[str]] = []
    seen: set[tuple[str, ...]] = set()
    for grid in grids:
        axes: dict[str, list[str]] = {}
        for o in parser.parse_overrides([f"{k}={v}" for k, v in grid.items()]):
            axes[o.key_or_group] = _values(o)
        for key, lines in given.items():
            if key in axes:  # narrowed to the values the command line gives
                wanted = {_value_part(line) for line in lines}
                axes[key] = [line for line in axes[key] if _value_part(line) in wanted]
            else:
                axes[key] = lines
        for job in itertools.product(*axes.values()):
            if job not in seen:
                seen.add(job)
                jobs.append(list(job))
    if not jobs:
        given_lines = " ".join(o.input_line for o in overrides)
        raise HydraException(
            f"the overrides {given_lines!r} leave no job of the sweep's {len(grids)} grids: "
            "give values that a grid sweeps"
        )
    return jobs


class GridsSweeper(BasicSweeper):
    """Hydra's basic sweeper, its ``params`` a grid or a list of grids (see the module)."""

    def __init__(self, max_batch_size: Optional[int], params: Any = None) -> None:
        self.grids = grids_of(params)
        super().__init__(max_batch_size=max_batch_size, params={})

    # BasicSweeper.sweep calls it with the command line's overrides (its own params are empty)
    def split_arguments(
        self, overrides: list[Override], max_batch_size: Optional[int]
    ) -> list[list[list[str]]]:
        """The command line's overrides applied to the grids, in batches of the launcher."""
        assert self.hydra_context is not None
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        jobs = grid_jobs(self.grids, overrides, parser)
        # as the basic sweeper: None or -1 hands every job to the launcher at once
        size = len(jobs) if max_batch_size in (None, -1) else max_batch_size
        return [jobs[i : i + size] for i in range(0, len(jobs), size)]
