"""LeRobot: ``multi_task_dit`` (DDPM / flow-matching DiT) and ``pi0`` / ``pi0.5`` (flow-matching
action expert on a VLM prefix cache): adapters + stand-in reference modules.

LeRobot itself is not imported (it needs Python >= 3.12 and torch < 2.12); the stand-ins in
:mod:`~policyprune.adapters.lerobot.model` mirror its module tree, written from its source at
commit ``7427f318`` (:data:`~policyprune.adapters.lerobot.model.LEROBOT_COMMIT`).
"""

from .adapter import (
    LeRobotMultiTaskDiTAdapter,
    LeRobotMultiTaskDiTFlowAdapter,
    LeRobotPi0Adapter,
    schedule_for,
)
from .model import MultiTaskDiTConfig, MultiTaskDiTPolicy, PI0Config, PI0Policy, PI05Policy
from .presets import build_multi_task_dit, build_pi0, build_pi05

__all__ = [
    "LeRobotMultiTaskDiTAdapter",
    "LeRobotMultiTaskDiTFlowAdapter",
    "LeRobotPi0Adapter",
    "MultiTaskDiTConfig",
    "MultiTaskDiTPolicy",
    "PI05Policy",
    "PI0Config",
    "PI0Policy",
    "build_multi_task_dit",
    "build_pi0",
    "build_pi05",
    "schedule_for",
]
