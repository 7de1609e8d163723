"""Write docs/api.md from the docstrings of the public names (run: python docs/gen_api.py).

``tests/test_docs.py`` regenerates the page and fails when the committed one is stale, and checks
that every listed name has a docstring.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

# module -> the public names documented from it (policyprune's top level first)
SECTIONS: dict[str, list[str]] = {
    "policyprune": [
        "get_adapter",
        "register_adapter",
        "available_adapters",
        "score_blocks",
        "PruneConfig",
        "insert_gates",
        "remove_gates",
        "GateSet",
        "finalize",
        "PruneResult",
        "selection_result",
        "apply_prune",
        "save_pruned",
        "load_pruned",
        "read_prune_meta",
        "prune_and_finetune",
        "ConsistencyDistiller",
        "DistillConfig",
        "DistributionMatchingDistiller",
        "DistributionMatchingConfig",
        "TrajectoryDistiller",
        "TrajectoryConfig",
        "fit",
        "GenericAdapter",
        "with_example_inputs",
        "load_diffusion_policy",
        "export",
        "analyze",
    ],
    "policyprune.adapter": ["Adapter", "Block", "BlockGroup", "DenoiserInputs"],
    "policyprune.prune.scheme": ["plan_scheme", "parse_runs", "keep_masks", "NMRun"],
    "policyprune.prune.width": ["prune_mlp_width"],
    "policyprune.prune.encoder": [
        "prune_encoder_channels",
        "EncoderPruneReport",
        "EncoderDistiller",
    ],
    "policyprune.sampling.schedules": ["DiscreteSchedule", "EDMSchedule"],
    "policyprune.sampling.flow": ["FlowSchedule"],
    "policyprune.sampling.solvers": ["get_solver"],
    "policyprune.sampling": [
        "ConsistencySampler",
        "DDIMSampler",
        "DDPMSampler",
        "DPMSolverSampler",
        "EDMSampler",
        "FlowSampler",
    ],
    "policyprune.sampling.registry": ["build_sampler", "sampler_kind"],
    "policyprune.distill": ["distill"],
    "policyprune.distill.bank": ["build_bank", "BankBatches", "ConditionWindows", "concat_banks"],
    "policyprune.deploy.loop": ["export_loop_onnx", "run_loop", "trajectory_feeds"],
    "policyprune.deploy.policy_graph": ["export_policy", "PolicyGraph", "executed_steps"],
    "policyprune.deploy.executorch": [
        "export_executorch",
        "load_executorch",
        "executorch_unavailable_reason",
    ],
    "policyprune.deploy.quantize": ["quantize_onnx", "calibration_feeds", "QuantizeResult"],
    "policyprune.compress": ["compress", "CompressConfig", "Windows", "parse_obs_keys"],
    "policyprune.train": ["fit", "BatchStream", "NonFiniteError"],
    "policyprune.checkpoint": ["save_state", "load_state"],
    "policyprune.errors": [
        "InvalidValue",
        "InvalidType",
        "CorruptArtifact",
        "WriteFailed",
        "check_real",
        "check_int",
        "check_choice",
    ],
    "policyprune.atomic": ["atomic_path", "atomic_dir", "recover", "verify_manifest"],
    "policyprune.bench": ["PolicySpec", "compare"],
    "policyprune.bench.plan": ["measure", "choose", "pareto_front", "LatencyTable", "PlanRow"],
    "policyprune.bench.latency": ["parse_backends", "get_backend", "backend_key"],
}


def first_paragraph(doc: str) -> str:
    return inspect.cleandoc(doc).split("\n\n", 1)[0].replace("\n", " ")


def signature(obj: object) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""


def render() -> str:
    lines = [
        "# API reference",
        "",
        "Generated from the docstrings by `python docs/gen_api.py`; each docstring holds a short "
        "example.",
        "",
    ]
    for module_name, names in SECTIONS.items():
        module = importlib.import_module(module_name)
        lines += [f"## `{module_name}`", ""]
        for name in names:
            obj = getattr(module, name)
            kind = "class" if inspect.isclass(obj) else "def"
            lines += [f"### `{name}`", "", f"`{kind} {name}{signature(obj)}`", ""]
            lines += [first_paragraph(obj.__doc__ or ""), ""]
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    out = Path(__file__).with_name("api.md")
    out.write_text(render())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
