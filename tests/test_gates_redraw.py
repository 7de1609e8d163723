"""Gate masks are redrawn per pass however the model reaches its blocks (#16 items 7, 11), gating
that never reaches the blocks is an error (item 12), and blocks of changing width are refused
at insert_gates (item 4's last part).

Stand-ins behave like the upstream classes: a MoDE-like wrapper whose ``loss`` calls
``inner_model`` directly, a pi0-like model calling ``expert.model.forward(...)`` directly, and a
SmolVLA-like fused layer loop that calls the blocks' submodules but never the blocks.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

import policyprune as pp
from policyprune.errors import InvalidValue
from policyprune.generic import GenericAdapter

D = 16


class Block(nn.Module):
    """A pre-norm residual attention block."""

    def __init__(self, d: int = D, d_out: int | None = None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d_out or d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return (x if self.mlp[-1].out_features == x.shape[-1] else 0) + self.mlp(x)


class Stack(nn.Module):
    """``(sample (B, T, 2), t (B,)) -> (B, T, 2)`` through a list of blocks."""

    def __init__(self, n: int = 4, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.inp = nn.Linear(2, D)
        self.blocks = nn.ModuleList([Block() for _ in range(n)])
        self.out = nn.Linear(D, 2)

    def forward(self, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.inp(sample) + t.float()[:, None, None]
        for block in self.blocks:
            h = block(h)
        return self.out(h)


def example(batch: int = 4, seed: int = 0) -> pp.DenoiserInputs:
    g = torch.Generator().manual_seed(seed)
    return pp.DenoiserInputs(
        torch.randn(batch, 6, 2, generator=g), torch.rand(batch, generator=g), {}
    )


def config(scheme: str = "2:4") -> pp.PruneConfig:
    # scaling 1: draws are spread over the masks, so two draws of 16 samples never coincide.
    return pp.PruneConfig(scheme=scheme, scaling=(1.0, 1.0))


# ---- item 7: a loss that calls the inner model, not the wrapper ------------------------------
class MoDELike(nn.Module):
    """Upstream GCDenoiser's shape: forward scales and calls inner_model; loss calls inner_model
    directly, so the wrapper's own forward (and its hooks) never run in training."""

    def __init__(self) -> None:
        super().__init__()
        self.inner_model = Stack()

    def forward(self, sample: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.inner_model(sample * 0.5, sigma)

    def loss(self, sample: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        noised = sample + sigma[:, None, None] * torch.randn_like(sample)
        return (self.inner_model(noised, sigma) - sample).pow(2).mean()


def test_loss_calling_inner_model_twice_backpropagates_with_fresh_masks():
    m = MoDELike().train()
    gates = pp.insert_gates(m, config(), adapter=GenericAdapter())
    ex = example(batch=16)
    torch.manual_seed(0)
    draws = []
    for _ in range(3):
        m.loss(ex.sample, ex.t).backward()  # the old per-wrapper redraw failed here, 2nd time
        draws.append(gates._current[0].detach().clone())
        assert gates.logits[0].grad is not None and gates.logits[0].grad.abs().sum() > 0
    assert len({tuple(d.flatten().tolist()) for d in draws}) == 3


# ---- item 11: the denoiser module's forward is called as .forward(...) ------------------------
class ExpertModel(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList([Block() for _ in range(4)])
        self.norm = nn.LayerNorm(D)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            h = layer(h)
        return self.norm(h)


class Expert(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.model = ExpertModel()


class Pi0Like(nn.Module):
    """pi0's PaliGemmaWithExpertModel calls ``gemma_expert.model.forward(...)``: no hooks of
    ``gemma_expert.model`` fire, its layers are still called normally."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(1)
        self.action_in = nn.Linear(2, D)
        self.gemma_expert = Expert()
        self.action_out = nn.Linear(D, 2)

    def forward(self, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.action_in(sample) + t[:, None, None]
        return self.action_out(self.gemma_expert.model.forward(h))


class Pi0Adapter(GenericAdapter):
    """What a user writes: one denoiser call is one call of the expert model."""

    name = "pi0-like"

    def denoiser_module(self, policy: nn.Module) -> nn.Module:
        return policy.gemma_expert.model

    def example_inputs(self, policy, batch=1, generator=None) -> pp.DenoiserInputs:
        return example(batch)


def test_masks_are_redrawn_per_call_when_the_denoiser_forward_is_bypassed():
    m = Pi0Like().eval()
    ex = example()
    with torch.no_grad():
        ref = m(ex.sample, ex.t)
        gates = pp.insert_gates(m, config(), adapter=Pi0Adapter())
        gates.logits[0].copy_(torch.arange(6.0))  # argmax: keep blocks {2, 3}
        dropped = m(ex.sample, ex.t)
        assert not torch.allclose(dropped, ref)
        with gates.forced("all"):  # "all on" is the original model again, not the stale mask
            assert torch.equal(m(ex.sample, ex.t), ref)
        gates.logits[0].copy_(torch.arange(6.0).flip(0))  # argmax: keep blocks {0, 1}
        other = m(ex.sample, ex.t)
        assert not torch.allclose(other, dropped)
        with gates.forced([[1, 1, 0, 0]]):
            assert torch.equal(m(ex.sample, ex.t), other)
    m.train()
    torch.manual_seed(0)
    draws = []
    for _ in range(3):
        m(example(batch=16).sample, torch.zeros(16)).pow(2).mean().backward()
        draws.append(gates._current[0].detach().clone())
    assert len({tuple(d.flatten().tolist()) for d in draws}) == 3


def test_each_run_is_drawn_once_per_pass():
    m = Stack(n=4).train()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="1:2"), adapter=GenericAdapter())
    calls = []
    original = gates.draw_run
    gates.draw_run = lambda i, batch: calls.append(i) or original(i, batch)
    ex = example()
    for _ in range(2):
        m(ex.sample, ex.t)
    assert calls == [0, 1, 0, 1]  # per pass, each run drawn at its first block, not per block


# ---- item 12: a forward that never calls the blocks ------------------------------------------
class Fused(Stack):
    """SmolVLA's fused expert path: the layer loop calls the blocks' submodules itself."""

    def forward(self, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.inp(sample) + t[:, None, None]
        for block in self.blocks:
            n = block.norm(h)
            h = h + block.attn(n, n, n, need_weights=False)[0]
            h = h + block.mlp(h)
        return self.out(h)


class ForwardCalled(Stack):
    """Blocks run as ``block.forward(h)``: their hooks never fire either."""

    def forward(self, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h = self.inp(sample) + t[:, None, None]
        for block in self.blocks:
            h = block.forward(h)
        return self.out(h)


@pytest.mark.parametrize("model", [Fused, ForwardCalled])
def test_insert_gates_with_inputs_refuses_a_forward_that_never_calls_the_blocks(model):
    m = model().train()
    keys = list(m.state_dict())
    with pytest.raises(InvalidValue, match=r"would have no effect.*'blocks\.0', 'blocks\.1'"):
        pp.insert_gates(m, config(), adapter=GenericAdapter(), example_inputs=example())
    # The failed insert leaves the policy as it was: no gates, no hooks, same mode.
    assert not hasattr(m, "prune_gates") and list(m.state_dict()) == keys
    assert not any(b._forward_hooks or b._forward_pre_hooks for b in m.blocks)
    assert m.training and not m._forward_pre_hooks


def test_without_inputs_the_first_training_forward_raises():
    m = Fused()
    gates = pp.insert_gates(m, config(), adapter=GenericAdapter())  # no inputs: nothing to run
    assert gates.example_inputs is None
    ex = example()
    m.eval()(ex.sample, ex.t)  # eval calls are not the check
    with pytest.raises(InvalidValue, match="first training-mode forward of Fused ran without"):
        m.train()(ex.sample, ex.t)


def test_a_model_that_calls_its_blocks_passes_both_checks_and_the_check_then_unhooks():
    m = Stack().train()
    ex = example()
    gates = pp.insert_gates(m, config(), adapter=GenericAdapter(), example_inputs=ex)
    assert gates.example_inputs is ex and m.training  # the check ran in eval, mode restored
    assert len(m._forward_hooks) == 1  # the armed first-training-call check
    m(ex.sample, ex.t).sum().backward()
    assert not m._forward_hooks  # passed once: removed
    pp.remove_gates(m)
    assert not m._forward_pre_hooks and not any(b._forward_hooks for b in m.blocks)


def test_check_false_skips_the_checks():
    m = Fused().train()
    pp.insert_gates(m, config(), adapter=GenericAdapter(), example_inputs=example(), check=False)
    m(example().sample, example().t)  # no error: the user said the blocks are skipped on purpose


def test_the_insert_check_keeps_the_callers_rng():
    m = Stack()
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    pp.insert_gates(m, config(), adapter=StackAdapter(), example_inputs=None)
    assert torch.equal(torch.rand(3), expected)


class StackAdapter(GenericAdapter):
    """A generic subclass that builds example inputs (so insert_gates runs its check forward)."""

    name = "stack-with-inputs"

    def example_inputs(self, policy, batch=1, generator=None) -> pp.DenoiserInputs:
        return pp.DenoiserInputs(torch.randn(batch, 6, 2), torch.rand(batch), {})


# ---- heterogeneous widths --------------------------------------------------------------------
class Widening(Stack):
    """Same-class blocks whose width changes at block 1 (16 -> 32)."""

    def __init__(self) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Block(16), Block(16, 32), Block(32), Block(32)])
        self.out = nn.Linear(32, 2)


def test_blocks_whose_widths_change_are_refused_naming_blocks_and_shapes():
    m = Widening()
    with pytest.raises(InvalidValue) as info:
        pp.insert_gates(m, config(), adapter=GenericAdapter())
    text = str(info.value)
    assert "block group 'blocks': expected blocks of one width" in text
    assert "blocks.0 [16]" in text and "blocks.2 [32]" in text  # norm.weight of each block
    assert not hasattr(m, "prune_gates")


class HalvingBlock(Block):
    """Same parameter shapes as its siblings, but it halves the token axis."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x)[:, ::2]


def test_a_block_whose_output_shape_differs_is_named_at_the_check_forward():
    m = Stack(n=2)
    m.blocks = nn.ModuleList([HalvingBlock(), HalvingBlock()])
    with pytest.raises(InvalidValue, match=r"blocks\.0: expected a block whose output has its"):
        pp.insert_gates(
            m, pp.PruneConfig(scheme="1:2"), adapter=GenericAdapter(), example_inputs=example()
        )
