"""The SparseMAAC paper's environments (Rover-Tower, CTC, Grouped CTC) as PettingZoo envs.

Layers, bottom up: :mod:`envs.physics` (the fork's particle dynamics, batched over worlds),
:mod:`envs.streams` (one random stream per world, vectorized draws), the batched scenarios
(:mod:`envs.rover_tower`, :mod:`envs.treasure_collection`, interface in :mod:`envs.scenario`),
each the single declaration of its environment and registered in :mod:`envs.registry`, and the
one-world PettingZoo shells of :mod:`envs.parallel_env`.

Example:
    >>> import envs
    >>> env = envs.make_env("treasure_collection")
    >>> obs, infos = env.reset(seed=0)
    >>> env.possible_agents[-1], obs["collector_0"].dtype
    ('deposit_1', dtype('float64'))
"""

from .ground_truth import attention_ground_truth
from .parallel_env import (
    GroupedTreasureCollectionEnv,
    RoverTowerEnv,
    ScenarioParallelEnv,
    TreasureCollectionEnv,
    make_env,
)
from .physics import ParticlePhysics
from .registry import (
    ENV_NAMES,
    SCENARIOS,
    register_scenario,
    scenario_class,
    scenario_defaults,
    scenario_options,
    unregister_scenario,
)
from .rover_tower import RoverTowerScenario
from .scenario import BatchedScenario
from .streams import RandomStreams
from .treasure_collection import GroupedTreasureCollectionScenario, TreasureCollectionScenario

__all__ = [
    "BatchedScenario",
    "ENV_NAMES",
    "GroupedTreasureCollectionEnv",
    "GroupedTreasureCollectionScenario",
    "ParticlePhysics",
    "RandomStreams",
    "RoverTowerEnv",
    "RoverTowerScenario",
    "SCENARIOS",
    "ScenarioParallelEnv",
    "TreasureCollectionEnv",
    "TreasureCollectionScenario",
    "attention_ground_truth",
    "make_env",
    "register_scenario",
    "scenario_class",
    "scenario_defaults",
    "scenario_options",
    "unregister_scenario",
]
