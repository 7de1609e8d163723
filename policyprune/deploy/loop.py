"""Loop export: a K-step sampler as one step graph inside an ONNX ``Loop``.

The unrolled export (:class:`~policyprune.deploy.wrap.SamplerGraph`) traces every step, so its
export time and file grow with the steps: a 100-step teacher takes minutes and 100 copies of the
network. Here the step is traced once, :class:`LoopStepGraph` ``(x, row, [noise], *prepared) ->
x_next``, with the per-step constants as a tensor row (``sampler.loop_table()``: times and
coefficients, one row per step), and :func:`loop_model` wraps it in an ONNX ``Loop`` whose body
gathers row ``k`` (and step noise ``k``) by the iteration number. The graph takes the same
inputs as the unrolled one and gives the same ``action``; the adapter's once-per-chunk
``prepare_condition`` runs once, before the loop, and the body reads its outputs from the outer
scope.

Example:
    >>> import torch
    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling import DDPMSampler
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DDPMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=10)
    >>> cond = {"cond": torch.randn(2, 2, 4)}
    >>> noise, steps = torch.randn(2, 8, 2), torch.randn(9, 2, 8, 2)
    >>> torch.allclose(run_loop(s, noise, cond, steps), s(noise, cond, steps), atol=1e-6)
    True
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..adapter import Conditioning
from .wrap import (
    RESERVED,
    GraphModule,
    SamplerGraph,
    _unique_names,
    graph_name,
    split_condition,
)

#: names the assembled graph uses for its own values (prefixes keep the two subgraphs apart)
_STEP, _PREP = "step/", "prep/"


def loop_noise(sampler: nn.Module, step_noise: Tensor | None, like: Tensor) -> Tensor | None:
    """The per-step noise the loop gathers from: ``step_noise`` (K - 1, B, *A) with a zero row
    for the last step, or ``None`` for a sampler without step noise."""
    if not sampler.needs_step_noise:
        return None
    zeros = torch.zeros_like(like)[None]  # (1, B, *A)
    if step_noise is None or step_noise.shape[0] == 0:
        return zeros
    return torch.cat([step_noise, zeros])  # (K, B, *A)


@torch.no_grad()
def run_loop(
    sampler: nn.Module, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
) -> Tensor:
    """The loop form in torch (what the exported graph computes): ``nfe`` applications of
    ``sampler.loop_step`` from ``noise * loop_init_scale`` (the module example compares it with
    the sampler itself).

    >>> run_loop(None, torch.zeros(1), {})
    Traceback (most recent call last):
    ...
    AttributeError: 'NoneType' object has no attribute 'loop_table'
    """
    table = sampler.loop_table().to(noise.dtype)
    prepared = sampler.adapter.prepare_condition(sampler.policy, cond)
    steps = loop_noise(sampler, step_noise, noise)
    x = noise * sampler.loop_init_scale

    def denoise(x: Tensor, t: Tensor) -> Tensor:
        return sampler.adapter.denoise_prepared(sampler.policy, x, t, prepared)

    for k in range(table.shape[0]):
        x = sampler.loop_step(x, table[k], None if steps is None else steps[k], denoise)
    return x


class LoopStepGraph(GraphModule):
    """One step of ``sampler`` as a tensor-only module: ``(x, row, [noise], *prepared) -> x``.

    ``row`` (C,) has no batch axis (``batch_axes`` maps it to ``None``); ``prepared`` are the
    tensor entries of ``adapter.prepare_condition`` on ``cond`` (static values are baked).
    """

    def __init__(self, sampler: nn.Module, cond: Conditioning) -> None:
        super().__init__()
        self.sampler = sampler
        policy, adapter = sampler.policy, sampler.adapter
        table = sampler.loop_table()  # raises NotImplementedError without a loop form
        with torch.no_grad():
            prepared = adapter.prepare_condition(policy, dict(cond))
        tensors, self.static = split_condition(prepared)
        self.cond_keys = tuple(tensors)
        names = _unique_names(self.cond_keys, (*RESERVED, "x", "row"))
        batch = next(iter(tensors.values())).shape[0] if tensors else 1
        like = next(iter(tensors.values()), None)
        dtype = like.dtype if like is not None and like.is_floating_point() else torch.float32
        x = torch.zeros(batch, *sampler.action_shape, dtype=dtype)
        self.uses_noise = bool(sampler.needs_step_noise)
        self._examples = {"x": x, "row": table[0].to(dtype)}
        if self.uses_noise:
            self._examples["noise"] = x.clone()
        self._examples.update(zip(names, tensors.values()))
        self.prepared_names = names
        self.input_names = tuple(self._examples)
        self.output_names = ("x_next",)
        self.batch_axes = {n: (None if n == "row" else 0) for n in self.input_names}

    def example_inputs(
        self, batch: int = 1, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        from .wrap import resize_batch

        return {
            n: (
                self._examples[n]
                if self.batch_axes[n] is None
                else resize_batch(self._examples[n], batch, 0, generator)
            )
            for n in self.input_names
        }

    def forward(self, *inputs: Tensor) -> Tensor:
        x, row = inputs[0], inputs[1]
        noise = inputs[2] if self.uses_noise else None
        cond = inputs[3 if self.uses_noise else 2 :]
        prepared = {**dict(zip(self.cond_keys, cond)), **self.static}
        policy, adapter = self.sampler.policy, self.sampler.adapter

        def denoise(x: Tensor, t: Tensor) -> Tensor:
            return adapter.denoise_prepared(policy, x, t, prepared)

        return self.sampler.loop_step(x, row, noise, denoise)  # (B, *A)


def _prepare_outputs(sampler: nn.Module, outer: SamplerGraph) -> dict[str, str]:
    """Prepared key -> the outer graph value it is: a condition input passed through, or a
    ``prepare_condition`` output (``prep/<name>``)."""
    cond = {k: v for k, v in zip(outer.cond_keys, outer._examples.values())}
    with torch.no_grad():
        prepared, _ = split_condition(
            sampler.adapter.prepare_condition(sampler.policy, {**cond, **outer.static})
        )
    names = dict(zip(outer.cond_keys, outer.input_names))
    return {
        k: (names[k] if k in cond and cond[k] is v else _PREP + graph_name(k))
        for k, v in prepared.items()
    }


def loop_model(
    sampler: nn.Module,
    step_model: Any,
    prepare_model: Any | None,
    outer: SamplerGraph,
    step: LoopStepGraph,
) -> Any:
    """The whole-sampler ONNX model: ``prepare_model`` (or nothing), then a ``Loop`` of
    ``step_model`` over ``sampler.loop_table()``; inputs and output as ``outer``'s."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    step_model = onnx.compose.add_prefix(step_model, _STEP)
    table = sampler.loop_table().numpy().astype(np.float32)
    k = table.shape[0]
    g_step = step_model.graph
    dtype = TensorProto.FLOAT
    source = _prepare_outputs(sampler, outer)
    # --- the loop body: gather this step's row (and noise), run the step, carry x ---------
    body_nodes = [
        helper.make_node("Gather", ["loop_table", "iter"], [_STEP + "row"], axis=0),
        helper.make_node("Identity", ["x_in"], [_STEP + "x"]),
        helper.make_node("Identity", ["cond_in"], ["cond_out"]),
    ]
    if step.uses_noise:
        body_nodes.append(
            helper.make_node("Gather", ["loop_noise", "iter"], [_STEP + "noise"], axis=0)
        )
    for key, name in zip(step.cond_keys, step.prepared_names):
        body_nodes.append(helper.make_node("Identity", [source[key]], [_STEP + name]))
    body_nodes += _topological(list(g_step.node))
    body_nodes.append(helper.make_node("Identity", [_STEP + "x_next"], ["x_out"]))
    body = helper.make_graph(
        body_nodes,
        "sampler_step",
        [
            helper.make_tensor_value_info("iter", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_in", dtype, None),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_out", dtype, None),
        ],
        initializer=list(g_step.initializer),
        value_info=list(g_step.value_info),
    )
    # --- the outer graph: [prepare], x0 = noise * scale, [noise rows], Loop ----------------
    nodes: list[Any] = []
    inits = [
        numpy_helper.from_array(table, "loop_table"),
        numpy_helper.from_array(np.array(k, dtype=np.int64), "loop_trips"),
        numpy_helper.from_array(np.array(True), "loop_true"),
        numpy_helper.from_array(np.array(sampler.loop_init_scale, np.float32), "loop_scale"),
        numpy_helper.from_array(np.array([0], dtype=np.int64), "loop_axis0"),
        numpy_helper.from_array(np.array(0.0, np.float32), "loop_zero"),
    ]
    if prepare_model is not None:
        prep = onnx.compose.add_prefix(prepare_model, _PREP)
        for name in outer.input_names:  # the prepare graph reads the outer inputs
            if any(i.name == _PREP + name for i in prep.graph.input):
                nodes.append(helper.make_node("Identity", [name], [_PREP + name]))
        nodes += list(prep.graph.node)
        inits += list(prep.graph.initializer)
    nodes.append(helper.make_node("Mul", ["noise", "loop_scale"], ["loop_x0"]))
    if step.uses_noise:
        nodes += [
            helper.make_node("Unsqueeze", ["noise", "loop_axis0"], ["loop_noise_like"]),
            helper.make_node("Mul", ["loop_noise_like", "loop_zero"], ["loop_noise_last"]),
        ]
        rows = ["loop_noise_last"]
        if outer.uses_step_noise:
            rows = ["step_noise", "loop_noise_last"]
        nodes.append(helper.make_node("Concat", rows, ["loop_noise"], axis=0))
    nodes.append(
        helper.make_node("Loop", ["loop_trips", "loop_true", "loop_x0"], ["action"], body=body)
    )
    inputs = []
    for name, value in outer._examples.items():
        shape = ["batch" if i == outer.batch_axes[name] else d for i, d in enumerate(value.shape)]
        inputs.append(helper.make_tensor_value_info(name, dtype, shape))
    out_shape = ["batch", *sampler.action_shape]
    graph = helper.make_graph(
        nodes,
        "policyprune_loop_sampler",
        inputs,
        [helper.make_tensor_value_info("action", dtype, out_shape)],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=list(step_model.opset_import))
    model.ir_version = step_model.ir_version
    return model


def export_loop_onnx(
    sampler: nn.Module,
    path: Any,
    cond: Conditioning | None = None,
    *,
    optimize: bool = True,
    opset: int | None = None,
    precision: str = "fp32",
    calibration: Any = None,
) -> SamplerGraph:
    """Export ``sampler`` in loop form to ``path`` (atomically); returns the unrolled
    :class:`SamplerGraph` with the same inputs (the torch reference for parity). Parity is
    :func:`policyprune.export`'s job (``loop=True``), which calls this.

    ``precision`` other than ``"fp32"`` (``"fp16"``, ``"int8-dynamic"``, ``"int8-static"``)
    quantises the *step* graph with :func:`~policyprune.deploy.quantize.quantize_onnx` before
    it goes into the loop body: ONNX Runtime's quantiser works on the top-level graph only and
    would leave a ``Loop`` body in fp32. The once-per-chunk prepare graph stays fp32.
    ``calibration`` (``int8-static``): feeds of the step graph's inputs (``x``, ``row``,
    [``noise``], prepared condition); by default :func:`trajectory_feeds` (the sampler's own
    trajectories on the example condition: the condition is not your data).

    Sketch, not run as a doctest (it traces a step graph, seconds)::

        export_loop_onnx(DDPMSampler(policy, adapter, schedule, 100), "teacher.onnx")

    >>> export_loop_onnx(torch.nn.Linear(2, 2), "x.onnx")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    TypeError: sampler: expected an nn.Module with the policyprune sampler interface ...
    """
    import tempfile
    from pathlib import Path

    import onnx

    from ..atomic import atomic_path
    from .onnx import ExportError, export_onnx
    from .wrap import PrepareGraph

    outer = SamplerGraph(sampler, cond)
    if any(v.dtype != torch.float32 for v in outer._examples.values()):
        raise ExportError("loop export: float32 condition tensors only (cast the others)")
    cond = outer.condition()
    step = LoopStepGraph(sampler, cond)
    with tempfile.TemporaryDirectory() as tmp:
        step_path = Path(tmp) / "step.onnx"
        export_onnx(step, step_path, optimize=optimize, opset=opset)
        if precision != "fp32":
            step_path = _quantized_step(step, step_path, precision, calibration)
        step_model = _inline(onnx.load(str(step_path)))
        prepare_model = None
        if any(v.startswith(_PREP) for v in _prepare_outputs(sampler, outer).values()):
            prep = PrepareGraph(sampler.policy, sampler.adapter, cond)
            export_onnx(prep, Path(tmp) / "prep.onnx", optimize=optimize, opset=opset)
            prepare_model = _inline(onnx.load(str(Path(tmp) / "prep.onnx")))
        model = loop_model(sampler, step_model, prepare_model, outer, step)
    with atomic_path(path, "ONNX path") as out:
        onnx.save(model, str(out))
        onnx.checker.check_model(str(out), full_check=False)
    return outer


def trajectory_feeds(
    step: LoopStepGraph, draws: int = 4, max_feeds: int = 32, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """Calibration feeds for the step graph from the sampler's own trajectories: ``draws``
    chunks sampled in torch from random noise on the example condition, the inputs of every
    step recorded, at most ``max_feeds`` of them kept (evenly spaced). Random step inputs
    would calibrate ``x`` and the per-step row at values the loop never sees.

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling import DDIMSampler
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DDIMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=4)
    >>> feeds = trajectory_feeds(LoopStepGraph(s, {"cond": torch.randn(1, 2, 4)}), draws=2)
    >>> len(feeds), sorted(feeds[0])
    (8, ['cond', 'row', 'x'])
    """
    from .onnx import to_numpy_feeds

    gen = torch.Generator().manual_seed(seed)
    table = step.sampler.loop_table()
    feeds: list[dict[str, Tensor]] = []
    with torch.no_grad():
        for _ in range(draws):
            inputs = step.example_inputs(batch=1, generator=gen)
            x = torch.randn(inputs["x"].shape, generator=gen) * step.sampler.loop_init_scale
            for k in range(table.shape[0]):
                inputs = {**inputs, "x": x, "row": table[k].to(x.dtype)}
                if step.uses_noise:
                    inputs["noise"] = torch.randn(x.shape, generator=gen)
                feeds.append(dict(inputs))
                x = step(*inputs.values())
    keep = np.unique(np.linspace(0, len(feeds) - 1, min(max_feeds, len(feeds))).round())
    return [to_numpy_feeds(feeds[int(i)]) for i in keep]


def _quantized_step(step: LoopStepGraph, path: Any, precision: str, calibration: Any) -> Any:
    """The step graph at ``path`` quantised to ``precision`` (a sibling file)."""
    from .quantize import quantize_onnx

    if precision == "int8-static" and calibration is None:
        calibration = trajectory_feeds(step)
    out = path.with_suffix(f".{precision}.onnx")
    quantize_onnx(path, out, precision, calibration=calibration, draws=2)
    return out


def _topological(nodes: list[Any]) -> list[Any]:
    """``nodes`` in an order where every node comes after the nodes whose outputs it reads
    (ORT's fp16 converter appends its input casts at the end; the checker wants order)."""
    producer = {out: i for i, n in enumerate(nodes) for out in n.output if out}
    done: set[int] = set()
    order: list[Any] = []

    def visit(i: int) -> None:
        stack = [(i, iter(nodes[i].input))]
        done.add(i)
        while stack:
            j, inputs = stack[-1]
            for name in inputs:
                k = producer.get(name)
                if k is not None and k not in done:
                    done.add(k)
                    stack.append((k, iter(nodes[k].input)))
                    break
            else:
                stack.pop()
                order.append(nodes[j])

    for i in range(len(nodes)):
        if i not in done:
            visit(i)
    return order


def _inline(model: Any) -> Any:
    """``model`` with its local functions inlined (the loop body cannot carry functions)."""
    if len(model.functions):
        import onnx.inliner

        model = onnx.inliner.inline_local_functions(model)
    return model


__all__ = [
    "LoopStepGraph",
    "export_loop_onnx",
    "loop_model",
    "loop_noise",
    "run_loop",
    "trajectory_feeds",
]
