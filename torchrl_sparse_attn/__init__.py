"""SparseMAAC as a TorchRL plugin.

Attention normalizers (γ-sparsemax, sparsemax, 1.5-entmax, masked softmax) behind one registry,
MAAC's attention critic with a pluggable normalizer, MAAC's per-agent categorical policies, the
multi-agent soft actor-critic loss with the counterfactual baseline, MAAC's update (optimizers,
``1/N`` scaling, clipping, soft targets), MAAC's replay-buffer reward standardization, and a
trainer running MAAC's schedule over TorchRL collectors and replay buffers.
"""

from .actor import MAACActor, make_maac_actor
from .critic import SparseAttentionCritic
from .loss import MAACLoss
from .normalizers import (
    entmax15,
    gamma_sparsemax,
    make_normalizer,
    masked_softmax,
    normalizer_names,
    register_normalizer,
    sparsemax,
)
from .replay import RewardStandardization, make_standardized_replay_buffer
from .specs import AttentionCriticGroupSpec, MAACActorGroupSpec, group_specs_from_env
from .updater import MAACOptimConfig, MAACUpdater

__all__ = [
    "AttentionCriticGroupSpec",
    "MAACActor",
    "MAACActorGroupSpec",
    "MAACLoss",
    "MAACOptimConfig",
    "MAACUpdater",
    "RewardStandardization",
    "SparseAttentionCritic",
    "entmax15",
    "gamma_sparsemax",
    "group_specs_from_env",
    "make_maac_actor",
    "make_normalizer",
    "make_standardized_replay_buffer",
    "masked_softmax",
    "normalizer_names",
    "register_normalizer",
    "sparsemax",
]
__version__ = "0.1.0"
