"""Push-T low-dimensional benchmark of policyprune (LightDP Table 2 on CPU).

Modules: :mod:`.obs` (the 20-D keypoint observation), :mod:`.policy` (model config, checkpoints,
the chunked policy), :mod:`.env_runner` (batched gym-pusht evaluation), :mod:`.train_teacher`,
:mod:`.compress` (one sweep cell), :mod:`.sweep` (the resumable sweep), :mod:`.measure`
(params / FLOPs / ONNX Runtime latency), :mod:`.results` and :mod:`.plot`.

Run from the repository root, e.g. ``python -m benchmarks.pusht.sweep --smoke``.
"""
