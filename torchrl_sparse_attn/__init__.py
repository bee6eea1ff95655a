"""SparseMAAC as a TorchRL plugin.

Attention normalizers (γ-sparsemax, sparsemax, 1.5-entmax, masked softmax), MAAC's attention
critic with a pluggable normalizer, MAAC's per-agent categorical policies, the multi-agent soft
actor-critic loss with the counterfactual baseline, MAAC's replay-buffer reward standardization,
and a trainer running MAAC's schedule over TorchRL collectors and replay buffers.
"""

from .actor import MAACActor, MAACActorGroupSpec, make_maac_actor
from .critic import AttentionCriticGroupSpec, SparseAttentionCritic
from .loss import MAACLoss
from .normalizers import entmax15, gamma_sparsemax, make_normalizer, masked_softmax, sparsemax
from .replay import RewardStandardization, make_standardized_replay_buffer

__all__ = [
    "AttentionCriticGroupSpec",
    "MAACActor",
    "MAACActorGroupSpec",
    "MAACLoss",
    "RewardStandardization",
    "SparseAttentionCritic",
    "entmax15",
    "gamma_sparsemax",
    "make_maac_actor",
    "make_normalizer",
    "make_standardized_replay_buffer",
    "masked_softmax",
    "sparsemax",
]
__version__ = "0.1.0"
