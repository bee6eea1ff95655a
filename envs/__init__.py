"""The SparseMAAC paper's environments (Rover-Tower, CTC, Grouped CTC) as PettingZoo envs.

Layers, bottom up: :mod:`envs.physics` (the fork's particle dynamics, batched over worlds),
:mod:`envs.streams` (one random stream per world, vectorized draws), the batched scenarios
(:mod:`envs.rover_tower`, :mod:`envs.treasure_collection`, interface in :mod:`envs.scenario`),
and the one-world PettingZoo shells of :mod:`envs.parallel_env`.

Example:
    >>> import envs
    >>> env = envs.make_env("treasure_collection")
    >>> obs, infos = env.reset(seed=0)
    >>> env.possible_agents[-1], obs["collector_0"].dtype
    ('deposit_1', dtype('float64'))
"""

from .parallel_env import (
    ENV_NAMES,
    GroupedTreasureCollectionEnv,
    RoverTowerEnv,
    ScenarioParallelEnv,
    TreasureCollectionEnv,
    make_env,
)
from .physics import ParticlePhysics
from .rover_tower import RoverTowerScenario
from .scenario import BatchedScenario
from .streams import RandomStreams
from .treasure_collection import GroupedTreasureCollectionScenario, TreasureCollectionScenario

#: Registry name -> batched scenario class (what the vectorized backends step).
SCENARIOS = {
    "rover_tower": RoverTowerScenario,
    "treasure_collection": TreasureCollectionScenario,
    "grouped_treasure_collection": GroupedTreasureCollectionScenario,
}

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
    "make_env",
]
