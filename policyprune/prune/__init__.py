"""Stage 1, learnable depth pruning: N:M schemes, block scores, Gumbel-softmax gates, the
physical cut, pruned models on disk, and the reference prune + fine-tune driver.

Modules: :mod:`.scheme` (N:M runs), :mod:`.scoring` (SVD residual and baselines),
:mod:`.gates` (learnable keep-masks), :mod:`.result` (what is kept), :mod:`.surgery`
(``finalize`` / ``apply_prune``), :mod:`.storage` (``save_pruned`` / ``load_pruned``),
:mod:`.width` (optional MLP width), :mod:`.encoder` (observation-encoder channel width and
feature distillation), :mod:`.finetune` (``prune_and_finetune``).

Example:
    >>> from policyprune.prune import PruneResult
    >>> PruneResult(adapter="dpt", scheme="2:4", kept={"decoder": [0, 2]},
    ...             original_depth={"decoder": 4}).depth()
    {'decoder': 2}
"""

from __future__ import annotations

from .encoder import EncoderDistiller, EncoderPruneReport, prune_encoder_channels
from .gates import GateSet, PruneConfig, insert_gates, remove_gates
from .result import PruneResult, gate_result, selection_result
from .scheme import plan_scheme
from .scoring import score_blocks
from .storage import PruneMeta, load_pruned, read_prune_meta, save_pruned
from .surgery import apply_prune, count_parameters, finalize

__all__ = [
    "EncoderDistiller",
    "EncoderPruneReport",
    "GateSet",
    "PruneConfig",
    "PruneMeta",
    "PruneResult",
    "apply_prune",
    "count_parameters",
    "finalize",
    "gate_result",
    "insert_gates",
    "load_pruned",
    "plan_scheme",
    "prune_encoder_channels",
    "read_prune_meta",
    "remove_gates",
    "save_pruned",
    "score_blocks",
    "selection_result",
]
