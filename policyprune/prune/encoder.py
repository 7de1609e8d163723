"""Compress the observation encoder too: conv-channel width pruning and feature distillation.

After depth pruning and step distillation the sampler of an image policy costs a few
milliseconds, and its observation encoder (a ResNet-18 in Diffusion Policy's image policies)
is most of what is left. Two pieces, generic over any ``nn.Module`` encoder:

* :func:`prune_encoder_channels` removes a fraction ``ratio`` of the channels of every conv /
  linear layer (torch-pruning's ``DependencyGraph`` finds which layers share a channel
  dimension: residual adds, norms, the next layer's inputs) by magnitude, on a **copy**, and
  checks the copy: it runs on the example inputs, its output has the original's shape (the
  last layer is left alone, so the denoiser's conditioning still fits) and is finite, and every
  ``GroupNorm`` is still valid.
* :class:`EncoderDistiller` trains the pruned copy to give the unpruned encoder's features
  (MSE, optionally plus a cosine term) on the user's own images, in the user's loop or in
  :func:`policyprune.train.fit` (save / load and bit-identical resume as the other distillers).

**GroupNorm.** A ``GroupNorm(G, C)`` needs ``C % G == 0``. Here ``G`` is kept and every group
loses the same number of channels, its own least important ones: a kept channel is normalised
with a subset of the channels it was normalised with before, and ``C`` stays divisible by
``G``. So the kept width of a channel dimension is a multiple of ``lcm(G of its norms,
round_to)`` (at least one such multiple). torch-pruning's ``MetaPruner`` does not get this
right in 1.6.1: its ``round_to`` is applied to the whole width while the pruned count is per
group, and on Diffusion Policy's encoder (``GroupNorm(C // 16, C)``) ``pruning_ratio=0.75,
round_to=8`` leaves every layer unpruned; hence the selection below.

What is left unpruned, and said in the report: channel dimensions that pass through a reshape
or flatten (torch-pruning maps indices through them; e.g. a spatial-softmax keypoint layer,
whose keypoints are interleaved into (x, y) pairs), grouped / depthwise convolutions, and the
layers in ``ignored_layers`` (default: the last conv / linear layer, the output projection).

Example:
    >>> import torch
    >>> from torch import nn
    >>> _ = torch.manual_seed(0)
    >>> enc = nn.Sequential(nn.Conv2d(3, 32, 3, padding=1), nn.GroupNorm(4, 32), nn.ReLU(),
    ...     nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GroupNorm(4, 64), nn.ReLU(),
    ...     nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(64, 16))
    >>> images = torch.rand(8, 3, 16, 16)
    >>> small, report = prune_encoder_channels(enc, images[:2], ratio=0.5)
    >>> report.channels["3"], report.norm_groups["4"], small(images).shape
    ((64, 32), 4, torch.Size([8, 16]))
    >>> d = EncoderDistiller(enc, small)
    >>> opt = torch.optim.Adam(small.parameters(), 1e-3)
    >>> before = d.evaluate([images])["rel_mse"]
    >>> for _ in range(20):
    ...     opt.zero_grad(); d.loss(images).backward(); opt.step()
    >>> d.evaluate([images])["rel_mse"] < before
    True
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ..errors import InvalidType, InvalidValue, check_int, check_real, check_type
from .scoring import preserved_modes

#: What example inputs / batches may be: one tensor (``encoder(x)``), a tuple or list
#: (``encoder(*x)``) or a dict of keyword tensors (``encoder(**x)``).
Inputs = Tensor | Sequence[Tensor] | Mapping[str, Tensor]

_INPUTS = "a tensor, a tuple / list of tensors (positional) or a dict of tensors (keywords)"
FORMAT = "policyprune.encoder_distill/1"


# ---- helpers -------------------------------------------------------------------------------
def _check_inputs(field_name: str, inputs: Any) -> Inputs:
    if isinstance(inputs, Tensor):
        return inputs
    if isinstance(inputs, Mapping):
        values = list(inputs.values())
    elif isinstance(inputs, (tuple, list)):
        values = list(inputs)
    else:
        raise InvalidType(field_name, _INPUTS, type(inputs).__name__)
    if not values or not all(isinstance(v, Tensor) for v in values):
        got = [type(v).__name__ for v in values] or "an empty container"
        raise InvalidType(field_name, _INPUTS, got)
    return inputs


def _call(module: nn.Module, inputs: Inputs) -> Any:
    # the calling convention torch-pruning's tracer uses too, so the trace is the real call
    if isinstance(inputs, Tensor):
        return module(inputs)
    if isinstance(inputs, Mapping):
        return module(**inputs)
    return module(*inputs)


def _tensors(field_name: str, out: Any) -> list[Tensor]:
    """The output's tensors (one tensor, or a tuple / list of them)."""
    items = list(out) if isinstance(out, (tuple, list)) else [out]
    if not items or not all(isinstance(t, Tensor) for t in items):
        raise InvalidType(
            field_name, "an encoder returning a tensor or a tuple of tensors", type(out).__name__
        )
    return items


@contextlib.contextmanager
def _evaluating(module: nn.Module) -> Iterator[None]:
    """Eval mode (so dropout does not fire and norms use running stats) and the CPU RNG
    forked, every module's ``training`` flag restored after."""
    with preserved_modes(module), torch.random.fork_rng(devices=[]):
        module.eval()
        yield


def _run(module: nn.Module, inputs: Inputs) -> list[Tensor]:
    with _evaluating(module), torch.no_grad():
        return [t.detach() for t in _tensors("encoder", _call(module, inputs))]


def _n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _widths(module: nn.Module) -> dict[str, tuple[int, int]]:
    """(in, out) width of every conv / linear / norm layer, by path."""
    out: dict[str, tuple[int, int]] = {}
    for name, m in module.named_modules():
        if isinstance(m, nn.modules.conv._ConvNd):
            out[name] = (m.in_channels, m.out_channels)
        elif isinstance(m, nn.Linear):
            out[name] = (m.in_features, m.out_features)
        elif isinstance(m, nn.GroupNorm):
            out[name] = (m.num_channels, m.num_channels)
        elif isinstance(m, nn.modules.batchnorm._BatchNorm):
            out[name] = (m.num_features, m.num_features)
    return out


def _ignored_names(encoder: nn.Module, ignored: Iterable[nn.Module | str] | None) -> list[str]:
    """Paths of the layers to leave alone; default the last conv / linear (the output head)."""
    names = {m: n for n, m in encoder.named_modules()}
    if ignored is None:
        heads = [n for n, m in encoder.named_modules() if isinstance(m, (nn.Linear, nn.Conv1d,
                 nn.Conv2d, nn.Conv3d))]  # fmt: skip
        return heads[-1:]
    if isinstance(ignored, (str, nn.Module)):
        ignored = [ignored]
    if not isinstance(ignored, Iterable):
        raise InvalidType(
            "ignored_layers", "None or a list of the encoder's modules or their paths",
            type(ignored).__name__,
        )  # fmt: skip
    out = []
    for i, item in enumerate(ignored):
        if isinstance(item, str):
            try:
                encoder.get_submodule(item)
            except AttributeError:
                raise InvalidValue(
                    f"ignored_layers[{i}]", "a path of one of the encoder's modules", repr(item)
                ) from None
            out.append(item)
        elif isinstance(item, nn.Module):
            if item not in names:
                raise InvalidValue(
                    f"ignored_layers[{i}]",
                    "a module of this encoder (or its path)",
                    f"a {type(item).__name__} that is not one of its submodules",
                )
            out.append(names[item])
        else:
            raise InvalidType(
                f"ignored_layers[{i}]", "an nn.Module of the encoder or its path",
                type(item).__name__,
            )  # fmt: skip
    return out


# ---- the report ------------------------------------------------------------------------------
@dataclass(frozen=True)
class EncoderPruneReport:
    """What :func:`prune_encoder_channels` changed, by module path.

    ``channels``: output width (old, new) of every conv / linear / norm layer whose output
    width changed; ``in_channels``: (old, new) input width of layers whose output width did not
    change (e.g. the kept output projection); ``norm_groups``: ``num_groups`` of every pruned
    ``GroupNorm`` (unchanged by design); ``skipped``: channel dimensions left at full width and
    why (keyed by the path of their first layer); ``params_before`` / ``params_after``;
    ``output_shapes``: the encoder's output shape(s) on the example inputs (the same before
    and after: checked).

    >>> r = EncoderPruneReport(0.5, 8, {"0": (32, 16)}, {}, {}, {}, 1000, 260, ((2, 16),))
    >>> r.param_fraction, r.to_json()["channels"]
    (0.26, {'0': [32, 16]})
    """

    ratio: float
    round_to: int
    channels: dict[str, tuple[int, int]]
    in_channels: dict[str, tuple[int, int]]
    norm_groups: dict[str, int]
    skipped: dict[str, str]
    params_before: int
    params_after: int
    output_shapes: tuple[tuple[int, ...], ...]
    notes: list[str] = field(default_factory=list)

    @property
    def param_fraction(self) -> float:
        """params after / params before (about ``(1 - ratio) ** 2`` for a plain conv stack)."""
        return self.params_after / self.params_before if self.params_before else 1.0

    def to_json(self) -> dict[str, Any]:
        """Plain data (lists for tuples), for reports."""
        return {
            "ratio": self.ratio,
            "round_to": self.round_to,
            "channels": {k: list(v) for k, v in self.channels.items()},
            "in_channels": {k: list(v) for k, v in self.in_channels.items()},
            "norm_groups": dict(self.norm_groups),
            "skipped": dict(self.skipped),
            "params_before": self.params_before,
            "params_after": self.params_after,
            "param_fraction": round(self.param_fraction, 4),
            "output_shapes": [list(s) for s in self.output_shapes],
            "notes": list(self.notes),
        }


# ---- pruning ------------------------------------------------------------------------------------
def _plan_and_prune(
    model: nn.Module, inputs: Inputs, ratio: float, round_to: int, ignored: list[str]
) -> dict[str, str]:
    """Prune ``model`` in place (the caller's copy); returns the skipped dimensions."""
    import torch_pruning as tp

    names = {m: n for n, m in model.named_modules()}
    ignored_modules = [m for n in ignored for m in model.get_submodule(n).modules()]
    with _evaluating(model), torch.enable_grad():
        # the tracer follows grad_fn, so it needs a graph even if the caller is in no_grad
        graph = tp.DependencyGraph().build_dependency(model, example_inputs=inputs)
    importance = tp.importance.GroupMagnitudeImportance(p=2, normalizer=None)
    roots = [nn.modules.conv._ConvNd, nn.Linear]
    skipped: dict[str, str] = {}
    plan = []  # (root module, its pruning function, channel indices to remove)
    # Every importance is computed on the unpruned weights before anything is removed.
    for group in list(
        graph.get_all_groups(ignored_layers=ignored_modules, root_module_types=roots)
    ):
        dep0 = group[0].dep
        root = dep0.target.module
        name = names.get(root, str(root))
        width = graph.get_out_channels(root)
        targets = [dep.target.module for dep, _ in group]
        if any(len(idxs) != width for _, idxs in group):
            skipped[name] = (
                "its channels pass through a reshape / flatten (index mapping not trusted)"
            )
            continue
        if any(isinstance(m, nn.modules.conv._ConvNd) and m.groups > 1 for m in targets):
            skipped[name] = "a grouped / depthwise convolution reads or writes these channels"
            continue
        norms = [m for m in targets if isinstance(m, nn.GroupNorm)]
        groups = math.lcm(1, *(m.num_groups for m in norms))
        if width % groups:
            skipped[name] = f"{width} channels are not divisible by the norms' groups ({groups})"
            continue
        unit = math.lcm(groups, round_to)
        keep = min(width, max(unit, int(round(width * (1 - ratio) / unit)) * unit))
        if keep >= width:
            if ratio > 0:
                skipped[name] = f"{width} channels: whole multiples of {unit} keep them all"
            continue
        imp = importance(group)
        if imp is None or tuple(imp.shape) != (width,):
            skipped[name] = "torch-pruning gives no per-channel importance for these layers"
            continue
        seg, per = width // groups, keep // groups
        drop: list[int] = []
        for g in range(groups):  # the same count from every norm group: its least important
            order = torch.argsort(-imp[g * seg : (g + 1) * seg].double().cpu(), stable=True)
            drop += (order[per:] + g * seg).tolist()
        plan.append((root, dep0.handler, sorted(drop)))
    for root, handler, drop in plan:
        group = graph.get_pruning_group(root, handler, drop)
        group.prune()
    return skipped


def prune_encoder_channels(
    encoder: nn.Module,
    example_inputs: Inputs,
    ratio: float = 0.5,
    *,
    round_to: int = 8,
    ignored_layers: Iterable[nn.Module | str] | None = None,
) -> tuple[nn.Module, EncoderPruneReport]:
    """A copy of ``encoder`` with ``ratio`` of the channels of each conv / linear layer removed
    (magnitude), checked on ``example_inputs``; ``encoder`` itself is not changed (keep it as
    the feature-distillation teacher).

    Args:
        encoder: any ``nn.Module`` of convs / linears / norms (a ResNet trunk, a whole
            observation encoder).
        example_inputs: one call's inputs: a tensor, a tuple of tensors or a dict of keyword
            tensors (the calling convention of :func:`torch_pruning` as well).
        ratio: fraction of every channel dimension to remove, in [0, 1) (as
            :func:`~policyprune.prune.width.prune_mlp_width`); parameters and FLOPs of a conv
            stack fall about as ``(1 - ratio) ** 2``.
        round_to: kept widths are multiples of ``lcm(round_to, GroupNorm groups)`` (module
            docstring), at least one such multiple.
        ignored_layers: modules of ``encoder`` (or their paths) whose output channels stay;
            default the last conv / linear layer, so the feature size is unchanged.

    Returns:
        ``(pruned copy, EncoderPruneReport)``; the copy has the encoder's training mode.

    Raises :class:`~policyprune.errors.InvalidValue` when the pruned copy's output shape differs
    (the output layer was not ignored) or it gives non-finite values, and ``InvalidValue`` /
    ``InvalidType`` for bad arguments, naming the field.

    >>> from torch import nn
    >>> enc = nn.Sequential(nn.Conv2d(3, 16, 3), nn.GroupNorm(2, 16), nn.ReLU(),
    ...     nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(16, 4))
    >>> small, r = prune_encoder_channels(enc, torch.rand(1, 3, 8, 8), ratio=0.5, round_to=4)
    >>> r.channels, r.in_channels, r.norm_groups
    ({'0': (16, 8), '1': (16, 8)}, {'5': (16, 8)}, {'1': 2})
    >>> prune_encoder_channels(enc, torch.rand(1, 3, 8, 8), ratio=1.0)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: ratio: expected a finite float in [0, 1), got 1.0
    """
    check_type("encoder", encoder, nn.Module, "an nn.Module (the observation encoder)")
    ratio = float(check_real("ratio", ratio, low=0, high=1, high_open=True))  # type: ignore[arg-type]
    round_to = int(check_int("round_to", round_to, low=1))  # type: ignore[arg-type]
    inputs = _check_inputs("example_inputs", example_inputs)
    ignored = _ignored_names(encoder, ignored_layers)
    try:
        before = _run(encoder, inputs)
    except (InvalidType, InvalidValue):
        raise
    except Exception as err:
        raise InvalidValue(
            "example_inputs", "inputs the encoder runs on", f"an error: {type(err).__name__}: {err}"
        ) from err
    widths0, params0 = _widths(encoder), _n_params(encoder)
    pruned = copy.deepcopy(encoder)
    skipped = _plan_and_prune(pruned, inputs, ratio, round_to, ignored)
    after = _run(pruned, inputs)
    shapes0, shapes1 = [tuple(t.shape) for t in before], [tuple(t.shape) for t in after]
    if shapes0 != shapes1:
        raise InvalidValue(
            "ignored_layers",
            f"the layers that fix the output shape {shapes0} (ignored: {ignored})",
            f"a pruned encoder giving {shapes1}",
            "pass ignored_layers=[the final projection] (it was pruned too)",
        )
    if not all(bool(torch.isfinite(t).all()) for t in after if t.is_floating_point()):
        raise InvalidValue("encoder", "a pruned copy with finite outputs", "nan or inf values")
    for name, m in pruned.named_modules():
        if isinstance(m, nn.GroupNorm) and (
            m.num_channels % m.num_groups or (m.affine and m.weight.numel() != m.num_channels)
        ):  # pruning has a bug if this fires: say which norm
            raise InvalidValue(
                f"GroupNorm {name!r}", "channels divisible by num_groups after pruning",
                f"{m.num_channels} channels in {m.num_groups} groups",
            )  # fmt: skip
    widths1 = _widths(pruned)
    channels = {n: (w[1], widths1[n][1]) for n, w in widths0.items() if widths1[n][1] != w[1]}
    in_channels = {
        n: (w[0], widths1[n][0])
        for n, w in widths0.items()
        if widths1[n][0] != w[0] and n not in channels
    }
    norm_groups = {
        n: m.num_groups
        for n, m in pruned.named_modules()
        if isinstance(m, nn.GroupNorm) and n in channels
    }
    report = EncoderPruneReport(
        ratio=ratio,
        round_to=round_to,
        channels=channels,
        in_channels=in_channels,
        norm_groups=norm_groups,
        skipped=skipped,
        params_before=params0,
        params_after=_n_params(pruned),
        output_shapes=tuple(shapes1),
        notes=[f"ignored (output channels kept): {ignored}"],
    )
    return pruned, report


# ---- feature distillation ----------------------------------------------------------------------
class EncoderDistiller:
    """Feature distillation of a pruned encoder (``student``) onto the unpruned one (``teacher``).

    ``loss(batch)``: the teacher's features (eval mode, no gradients) and the student's on the
    same inputs, ``mse + cosine_weight * (1 - cosine)`` (the cosine per sample, over its
    flattened features). A batch is the encoder's inputs (a tensor, a tuple of tensors) or a
    dict ``{"inputs": ..., "target": teacher features}`` with the features computed once by
    :meth:`targets` (a bank reused over epochs: the teacher is the expensive network).

    Args:
        teacher: the frozen encoder (never changed; its training mode is restored).
        student: the network to train (e.g. :func:`prune_encoder_channels`'s copy).
        cosine_weight: weight of the cosine term (0: MSE only).
        features: ``features(output) -> tensor``: the part of the encoder's output to match
            (default: the whole output, which must be one tensor), e.g. the image features
            without a position passed through.

    :meth:`standardize_from` makes the loss compare features standardised per dimension by
    the teacher's mean and std over a set of batches. Why: an encoder's features often vary
    across images far less than their mean size (a spatial softmax's keypoints mostly sit
    where they sit), so a raw MSE first spends its steps on the mean and only then on what
    tells images apart. On Push-T frames (ResNet-18 with a probe-fitted head, 75 % of its
    channels pruned, Adam 3e-3, 400 steps of 32 frames) the held-out error was 0.32 of the
    features' variance with standardised targets, 0.60 without. :meth:`evaluate` always
    reports raw-feature errors.

    The user's loop (or :func:`policyprune.train.fit` with ``state={"distiller": d}``)::

        d = EncoderDistiller(encoder, pruned)
        opt = torch.optim.AdamW(pruned.parameters(), 1e-3)
        for images in loader:
            opt.zero_grad(); d.loss(images).backward(); opt.step()
        d.save("runs/encoder", opt); d.evaluate(held_out)["rel_mse"]

    >>> from torch import nn
    >>> t = nn.Sequential(nn.Conv2d(3, 8, 3), nn.Flatten())
    >>> d = EncoderDistiller(t, copy.deepcopy(t), cosine_weight=0.1)
    >>> round(d.loss(torch.rand(2, 3, 5, 5)).item(), 6)  # the student is the teacher
    0.0
    """

    def __init__(
        self,
        teacher: nn.Module,
        student: nn.Module,
        *,
        cosine_weight: float = 0.0,
        features: Callable[[Any], Tensor] | None = None,
    ) -> None:
        check_type("teacher", teacher, nn.Module, "an nn.Module (the unpruned encoder)")
        check_type("student", student, nn.Module, "an nn.Module (the pruned encoder)")
        if student is teacher:
            raise InvalidValue(
                "student", "a separate (pruned) copy of the teacher", "the teacher itself"
            )
        self.cosine_weight = float(check_real("cosine_weight", cosine_weight, low=0))  # type: ignore[arg-type]
        if features is not None and not callable(features):
            raise InvalidType(
                "features", "None or a callable output -> tensor", type(features).__name__
            )
        self.teacher, self.student, self.features = teacher, student, features
        self.steps = 0  # loss() calls: restored on load, so counters resume
        #: per-feature (mean, std) of the teacher's features, when :meth:`standardize_from` ran
        self.stats: tuple[Tensor, Tensor] | None = None
        #: detached parts of the last :meth:`loss`: ``mse`` and ``cosine``
        self.last: dict[str, Tensor] = {}

    # ---- helpers --------------------------------------------------------------------------
    def _features(self, who: str, out: Any) -> Tensor:
        if self.features is not None:
            out = self.features(out)
        if not isinstance(out, Tensor) or not out.is_floating_point():
            raise InvalidType(
                f"{who} output", "a float tensor (pass features= to pick one from the output)",
                type(out).__name__,
            )  # fmt: skip
        return out

    @staticmethod
    def _split(batch: Any) -> tuple[Inputs, Tensor | None]:
        if isinstance(batch, Mapping):
            if "inputs" not in batch:
                raise InvalidValue(
                    "batch", "the encoder's inputs, or a dict with 'inputs' (and 'target')",
                    f"a dict with keys {sorted(batch)}",
                )  # fmt: skip
            target = batch.get("target")
            if target is not None and not isinstance(target, Tensor):
                raise InvalidType(
                    "batch['target']", "a tensor (from targets())", type(target).__name__
                )
            return _check_inputs("batch['inputs']", batch["inputs"]), target
        return _check_inputs("batch", batch), None

    def teacher_features(self, inputs: Inputs) -> Tensor:
        """The teacher's features on ``inputs`` (eval mode, no gradients, RNG untouched)."""
        with _evaluating(self.teacher), torch.no_grad():
            return self._features("teacher", _call(self.teacher, inputs)).detach()

    def targets(self, batch: Any) -> dict[str, Any]:
        """``{"inputs": ..., "target": teacher features}`` for ``batch``: compute the teacher
        once, train on the result many times."""
        inputs, _ = self._split(batch)
        return {"inputs": inputs, "target": self.teacher_features(inputs)}

    @torch.no_grad()
    def standardize_from(self, batches: Iterable[Any]) -> tuple[Tensor, Tensor]:
        """Set (and return) the per-feature mean and std of the teacher's features over
        ``batches`` (their ``"target"`` when given); the loss then compares ``(f - mean) /
        std``. A std below 1e-3 of the largest is raised to that, so a constant feature does
        not divide by zero."""
        feats = []
        for batch in batches:
            inputs, target = self._split(batch)
            feats.append((self.teacher_features(inputs) if target is None else target).double())
        if not feats:
            raise InvalidValue("batches", "at least one batch", "none")
        allf = torch.cat(feats)  # (N, ...)
        mean, std = allf.mean(0), allf.std(0, correction=0)
        std = std.clamp_min(max(float(std.max()) * 1e-3, 1e-12))
        like = feats[0]
        self.stats = (mean.to(like.device, torch.float32), std.to(like.device, torch.float32))
        return self.stats

    def _standardized(self, f: Tensor) -> Tensor:
        if self.stats is None:
            return f
        mean, std = self.stats
        return (f - mean.to(f)) / std.to(f)

    # ---- the loss --------------------------------------------------------------------------
    def loss(self, batch: Any) -> Tensor:
        """``mse + cosine_weight * (1 - cosine)`` of the student's features vs the teacher's."""
        inputs, target = self._split(batch)
        if target is None:
            target = self.teacher_features(inputs)
        got = self._features("student", _call(self.student, inputs))
        if got.shape != target.shape:
            raise InvalidValue(
                "student output", f"the teacher's feature shape {tuple(target.shape)}",
                tuple(got.shape),
            )  # fmt: skip
        got, target = self._standardized(got), self._standardized(target)
        mse = (got - target).pow(2).mean()
        cos = nn.functional.cosine_similarity(got.flatten(1), target.flatten(1), dim=1).mean()
        total = mse + self.cosine_weight * (1 - cos) if self.cosine_weight else mse
        self.steps += 1
        self.last = {"mse": mse.detach(), "cosine": cos.detach()}
        return total

    @torch.no_grad()
    def evaluate(self, batches: Iterable[Any]) -> dict[str, float]:
        """Feature error of the student over ``batches`` (eval mode): ``mse``, ``rel_mse``
        (the summed squared error over the teacher features' summed squared deviation from
        their mean over these samples: 0 is exact, 1 is as good as predicting the mean),
        ``cosine`` (mean per sample) and ``samples``."""
        err = cos_sum = 0.0
        t_sum: Tensor | None = None
        t_sq: Tensor | None = None
        n = 0
        with _evaluating(self.student):
            for batch in batches:
                inputs, target = self._split(batch)
                if target is None:
                    target = self.teacher_features(inputs)
                got = self._features("student", _call(self.student, inputs))
                t = target.double().flatten(1)  # (B, F)
                s = got.double().flatten(1)
                err += float((s - t).pow(2).sum())
                cos_sum += float(nn.functional.cosine_similarity(s, t, dim=1).sum())
                t_sum = t.sum(0) if t_sum is None else t_sum + t.sum(0)
                t_sq = t.pow(2).sum(0) if t_sq is None else t_sq + t.pow(2).sum(0)
                n += t.shape[0]
        if n == 0 or t_sum is None or t_sq is None:
            raise InvalidValue("batches", "at least one batch", "none")
        dev_sq = float((t_sq - t_sum.pow(2) / n).clamp_min(0).sum())
        feats = t_sum.numel()
        return {
            "mse": err / (n * feats),
            "rel_mse": err / dev_sq if dev_sq > 0 else math.inf,
            "cosine": cos_sum / n,
            "samples": n,
        }

    # ---- state ---------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """The JSON-able settings (``features`` is code: not stored)."""
        return {"cosine_weight": self.cosine_weight}

    def state_dict(self) -> dict[str, Any]:
        """``{"student": ..., "meta": {format, steps, config}}`` and, once
        :meth:`standardize_from` ran, ``"stats": {"mean", "std"}`` (tensors and plain JSON)."""
        state: dict[str, Any] = {
            "student": self.student.state_dict(),
            "meta": {"format": FORMAT, "steps": self.steps, "config": self.config()},
        }
        if self.stats is not None:
            state["stats"] = {"mean": self.stats[0], "std": self.stats[1]}
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (strict for the student: rebuild the pruned
        student the same way first; pruning is deterministic for the same teacher weights)."""
        missing = [k for k in ("student", "meta") if k not in state]
        if missing:
            raise InvalidValue("state", f"keys {missing} present", repr(sorted(state)))
        meta = state["meta"]
        if meta.get("format") != FORMAT:
            raise InvalidValue("state['meta']['format']", repr(FORMAT), repr(meta.get("format")))
        if meta.get("config") != self.config():
            warnings.warn(
                "loading an encoder-distillation state saved with other settings", stacklevel=2
            )
        steps = check_int("state['meta']['steps']", meta.get("steps"), low=0)
        stats = state.get("stats")
        if stats is not None and not (
            isinstance(stats, Mapping)
            and all(isinstance(stats.get(k), Tensor) for k in ("mean", "std"))
        ):
            raise InvalidValue("state['stats']", "a dict of tensors 'mean' and 'std'", repr(stats))
        self.student.load_state_dict(state["student"])
        self.steps = int(steps)  # type: ignore[arg-type]
        self.stats = None if stats is None else (stats["mean"], stats["std"])

    def save(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Write the student and counter (and the optimizer) to the checkpoint directory
        ``path`` (atomic, safetensors + JSON, no pickle)."""
        from ..distill.common import save_distiller  # lazy: keeps `import policyprune` light

        save_distiller(self, path, optimizer)

    def load(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Restore :meth:`save`'s directory (or a ``fit`` checkpoint saved with
        ``state={"distiller": d}``)."""
        from ..distill.common import load_distiller

        load_distiller(self, path, optimizer)


__all__ = ["EncoderDistiller", "EncoderPruneReport", "prune_encoder_channels"]
