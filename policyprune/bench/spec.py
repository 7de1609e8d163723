"""What to analyze: a policy's components, its adapter, its sampler and NFE.

A :class:`PolicySpec` holds the policy (the denoiser network), its adapter, the sampler that
runs it, and optional encoder :class:`Component` s that run once per action chunk before the
sampler (observation encoder, goal encoder). The denoiser component (one network call on
prepared conditioning) and, when the adapter hoists work out of the loop, the
``prepare_condition`` component are derived from the adapter, so any registered family works.

What-if compression: :meth:`PolicySpec.pruned` removes blocks by an N:M scheme (SVD-score
selection by default) on a copy, :meth:`PolicySpec.with_sampler` swaps the sampler (e.g. a
4-step consistency sampler); weights stay as they are, so only cost is meaningful.

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> spec = PolicySpec.from_policy(m, name="tiny")
    >>> spec.sampler_kind, spec.network_calls, [c.name for c in spec.components()]
    ('DDPMSampler', 100, ['denoiser'])
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import nn

from ..adapter import Adapter, Conditioning, DenoiserInputs, get_adapter
from ..deploy.wrap import DenoiserGraph, GraphModule, PrepareGraph, SamplerGraph, TensorCall
from ..errors import InvalidValue
from ..inputs import EXAMPLE_INPUTS_HINT, with_example_inputs

# The sampler registry moved to policyprune.sampling.registry; these names stay importable here.
from ..sampling.registry import (
    SAMPLER_CLASSES,
    SAMPLERS,
    TEACHER_KINDS,
    TEACHERS,
    build_sampler,
    default_schedule,
    sampler_kind,
)


@dataclass
class Component:
    """One part of the policy that runs ``calls`` times per action chunk.

    ``graph`` is a tensor-only module (:mod:`policyprune.deploy.wrap`) with example inputs;
    ``params_root`` is where its parameters are looked up (default: the graph itself);
    ``active_params`` is the MoE hook's count when known.

    >>> Component.from_module("goal encoder", nn.Linear(4, 8), {"goal": torch.zeros(1, 4)}).calls
    1
    """

    name: str
    graph: GraphModule
    calls: int = 1
    role: str = "encoder"
    params_root: nn.Module | None = None
    active_params: int | None = None

    @classmethod
    def from_module(
        cls,
        name: str,
        module: nn.Module,
        inputs: dict[str, torch.Tensor],
        calls: int = 1,
        output_names: Sequence[str] = ("output",),
    ) -> Component:
        """A component for any module called as ``module(*inputs.values())``.

        >>> c = Component.from_module("goal encoder", nn.Linear(4, 8), {"goal": torch.zeros(1, 4)})
        >>> c.graph.input_names
        ('goal',)
        """
        return cls(name, TensorCall(module, inputs, output_names), calls, "encoder", module)


@dataclass
class PolicySpec:
    """A policy to analyze: name, network, adapter, sampler, encoders, batch, notes.

    Build one with :meth:`from_policy`; presets (``adapter.presets()``) return one.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> spec = PolicySpec.from_policy(TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2,
    ...     cond_dim=4, n_layer=4, n_head=2, n_emb=16, causal_attn=True))
    >>> spec.sampler_kind, spec.network_calls
    ('DDPMSampler', 100)
    >>> small = spec.pruned("2:4").with_sampler("consistency", 4)
    >>> small.name, len(small.policy.decoder.layers)
    ('TransformerForDiffusion [2:4] [ConsistencySampler x4]', 2)
    """

    name: str
    policy: nn.Module
    adapter: Adapter
    sampler: nn.Module
    encoders: list[Component] = field(default_factory=list)
    batch: int = 1
    notes: list[str] = field(default_factory=list)
    cond: Conditioning | None = None
    #: whether :meth:`with_sampler` keeps the sampler's schedule (a schedule read with the
    #: policy, e.g. from its checkpoint) instead of the adapter's default
    keep_schedule: bool = False

    @classmethod
    def from_policy(
        cls,
        policy: nn.Module,
        adapter: Adapter | str | None = None,
        *,
        name: str | None = None,
        batch: int = 1,
        sampler: str | None = None,
        nfe: int | None = None,
        encoders: Sequence[Component] = (),
        notes: Sequence[str] = (),
        example_inputs: DenoiserInputs | None = None,
    ) -> PolicySpec:
        """Spec of a bare policy: its adapter (looked up when not given) and a default sampler.

        ``example_inputs`` (a :class:`policyprune.DenoiserInputs`) gives the shapes of one
        denoiser call when the adapter cannot build them (the generic fallback); the spec's
        adapter then answers from them (:func:`policyprune.inputs.with_example_inputs`).

        >>> import torch
        >>> from torch import nn
        >>> from policyprune import DenoiserInputs
        >>> class Net(nn.Module):  # found by the generic fallback: a list of attention blocks
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.inp = nn.Linear(2, 16)
        ...         self.blocks = nn.ModuleList([nn.TransformerEncoderLayer(16, 2, 32,
        ...             dropout=0.0, batch_first=True) for _ in range(2)])
        ...     def forward(self, sample, t, obs):
        ...         h = self.inp(sample) + obs[:, None] + t[:, None, None]
        ...         for block in self.blocks:
        ...             h = block(h)
        ...         return h[..., :2]
        >>> ex = DenoiserInputs(torch.zeros(1, 8, 2), torch.tensor([10]), {"obs": torch.zeros(1, 16)})
        >>> spec = PolicySpec.from_policy(Net(), sampler="consistency", nfe=4, example_inputs=ex)
        >>> spec.adapter.name, spec.network_calls, spec.sampler.action_shape
        ('generic', 4, (8, 2))
        """
        if not isinstance(policy, nn.Module):
            raise TypeError(f"policy: expected an nn.Module, got {type(policy).__name__}")
        if batch < 1:
            raise ValueError(f"batch: expected an integer >= 1, got {batch}")
        ad = adapter if isinstance(adapter, Adapter) else get_adapter(adapter or policy)
        if example_inputs is not None:
            ad = with_example_inputs(ad, example_inputs)
        policy.eval()
        try:
            smp = build_sampler(policy, ad, sampler, nfe)
        except NotImplementedError as err:  # the adapter cannot build inputs: say what to pass
            raise InvalidValue(
                "example_inputs",
                f"one denoiser call's inputs for {type(policy).__name__} (its adapter "
                f"{ad.name!r} cannot build them)",
                "None",
                EXAMPLE_INPUTS_HINT,
            ) from err
        return cls(
            name or type(policy).__name__, policy, ad, smp, list(encoders), batch, list(notes)
        )

    def with_example_inputs(self, example_inputs: DenoiserInputs) -> PolicySpec:
        """The same spec whose adapter answers ``example_inputs`` from the given ones (for a
        spec built by hand on an adapter that cannot build inputs).

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
        ...     n_head=2, n_emb=16, causal_attn=True)
        >>> spec = PolicySpec.from_policy(m)
        >>> ex = spec.adapter.example_inputs(m, batch=1)
        >>> spec.with_example_inputs(ex).condition() == ex.cond
        True
        """
        return replace(
            self,
            adapter=with_example_inputs(self.adapter, example_inputs),
            encoders=list(self.encoders),
            notes=list(self.notes),
        )

    # ---- derived ---------------------------------------------------------------------------
    @property
    def network_calls(self) -> int:
        """Network evaluations per action chunk (Heun counts two per step but the last); the
        sampler's own ``nfe`` counts solver steps."""
        return int(getattr(self.sampler, "network_calls", self.sampler.nfe))

    @property
    def nfe(self) -> int:
        """Deprecated name of :attr:`network_calls` (it read like the sampler's step count)."""
        warnings.warn(
            "PolicySpec.nfe is deprecated: use PolicySpec.network_calls (network evaluations "
            "per chunk; Sampler.nfe counts solver steps)",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.network_calls

    @property
    def sampler_kind(self) -> str:
        """The sampler's class name."""
        return type(self.sampler).__name__

    def condition(self) -> Conditioning:
        """Example conditioning at ``batch`` (the given one, else the adapter's)."""
        if self.cond is not None:
            return self.cond
        return self.adapter.example_inputs(self.policy, batch=self.batch).cond

    def hoists_condition(self) -> bool:
        """True when the adapter overrides ``prepare_condition`` (work done once per chunk)."""
        return type(self.adapter).prepare_condition is not Adapter.prepare_condition

    def prepare(self) -> Component | None:
        """The once-per-chunk ``prepare_condition`` component, when the adapter has one."""
        if not self.hoists_condition():
            return None
        graph = PrepareGraph(self.policy, self.adapter, self.condition())
        return Component("condition encoder (prepare_condition)", graph, 1, "prepare", self.policy)

    def denoiser(self) -> Component:
        """One denoiser call on prepared conditioning, ``calls`` = NFE."""
        ex = self.adapter.example_inputs(self.policy, batch=self.batch)
        cond = self.condition()
        with torch.no_grad():
            prepared = self.adapter.prepare_condition(self.policy, cond)
        graph = DenoiserGraph(self.policy, self.adapter, prepared, ex.sample, ex.t)
        active = self.adapter.active_parameters(self.policy)
        return Component("denoiser", graph, self.network_calls, "denoiser", self.policy, active)

    def components(self) -> list[Component]:
        """Encoders, then the prepare component (if any), then the denoiser."""
        prep = self.prepare()
        return [*self.encoders, *([prep] if prep else []), self.denoiser()]

    def sampler_graph(self) -> SamplerGraph:
        """The whole sampler as one graph (what :func:`policyprune.deploy.export` writes)."""
        return SamplerGraph(self.sampler, self.condition())

    # ---- what-if ---------------------------------------------------------------------------
    def with_sampler(
        self, kind: str | None = None, nfe: int | None = None, name: str | None = None
    ) -> PolicySpec:
        """The same policy under another sampler / NFE, on the current sampler's schedule when
        one was chosen for this policy (``keep_schedule``: e.g. a checkpoint's own) and the NFE
        fits it; otherwise on the adapter's default schedule (a teacher asked for more steps
        than the default grid gets a grid with that many).

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> spec = PolicySpec.from_policy(TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2,
        ...     cond_dim=4, n_layer=4, n_head=2, n_emb=16, causal_attn=True))
        >>> spec.with_sampler("consistency", 4).network_calls
        4
        """
        schedule = self.sampler.schedule if self.keep_schedule else None
        if schedule is not None and nfe is not None and nfe > schedule.num_steps:
            schedule = None
        if schedule is not None and nfe is None and (kind or "") in TEACHER_KINDS:
            nfe = schedule.num_steps  # the teacher's whole grid
        smp = build_sampler(self.policy, self.adapter, kind, nfe, schedule)
        label = name or f"{self.name} [{type(smp).__name__} x{smp.nfe}]"
        return replace(self, name=label, sampler=smp, notes=list(self.notes))

    def pruned(self, scheme: Any, method: str = "svd", name: str | None = None) -> PolicySpec:
        """A copy with blocks physically removed by ``scheme`` (N:M), each run keeping its N
        best blocks by ``method`` scores (``"first"``: the first N). Sampler kind kept.

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> spec = PolicySpec.from_policy(TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2,
        ...     cond_dim=4, n_layer=4, n_head=2, n_emb=16, causal_attn=True))
        >>> len(spec.pruned("2:4").policy.decoder.layers), len(spec.policy.decoder.layers)
        (2, 4)
        """
        from ..prune import apply_prune, selection_result

        policy = copy.deepcopy(self.policy)
        result = selection_result(policy, scheme, method=method, adapter=self.adapter)
        apply_prune(policy, result, self.adapter)
        policy.eval()
        smp = build_sampler(
            policy,
            self.adapter,
            _sampler_kind(self.sampler),
            self.sampler.nfe,
            self.sampler.schedule if self.keep_schedule else None,
        )
        kept = ", ".join(f"{g}: {k}" for g, k in result.kept.items())
        note = f"what-if depth {scheme}: kept blocks {kept} ({result.selection} selection)"
        return replace(
            self,
            name=name or f"{self.name} [{scheme}]",
            policy=policy,
            sampler=smp,
            notes=[*self.notes, note],
        )


def _sampler_kind(sampler: nn.Module) -> str:
    # The CLI name of a sampler's class; "" (the teacher default) for other samplers.
    return sampler_kind(sampler)


__all__ = [
    "SAMPLERS",
    "SAMPLER_CLASSES",
    "TEACHERS",
    "Component",
    "PolicySpec",
    "build_sampler",
    "default_schedule",
]
