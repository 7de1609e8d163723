"""What every distiller shares: DDP unwrapping, eval-mode calls of frozen networks, the process
rank, and seeds mixed from (seed, rank, call count) so that a resumed run redraws exactly.

Example:
    >>> from torch import nn
    >>> m = nn.Linear(1, 1).train()
    >>> with eval_mode(m):
    ...     m.training
    False
    >>> m.training, rank(), world_size()
    (True, 0, 1)
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ..errors import InvalidType, InvalidValue


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` / ``DataParallel`` wrapper (or itself).

    >>> m = nn.Linear(1, 1)
    >>> unwrap(m) is m
    True
    """
    if isinstance(module, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
        return module.module
    return module


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Run the block with ``module`` in eval mode; its previous mode is restored after."""
    was = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was)


def rank() -> int:
    """This process's rank in the default process group (0 without one)."""
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def world_size() -> int:
    """The default process group's size (1 without one)."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def mix_seed(seed: int, rank: int, count: int, multipliers: tuple[int, int, int]) -> int:
    """A 63-bit seed for call ``count`` of process ``rank``: distinct streams per (seed, rank,
    call), so a run resumes from its call count alone. Each distiller passes its own odd
    ``multipliers``, so two distillers never share a stream.

    >>> mix_seed(0, 0, 1, (3, 5, 7)), mix_seed(0, 1, 1, (3, 5, 7))
    (7, 12)
    """
    a, b, c = multipliers
    return ((seed * a + rank * b + count * c) % (1 << 64)) % (1 << 63)


class SeededGenerators:
    """One ``torch.Generator`` per device, re-seeded on every call from ``(seed, rank, count)``
    with a distiller's own odd ``multipliers`` (:func:`mix_seed`): the random stream of call
    ``count`` depends on nothing else, so a resumed run redraws exactly.

    >>> g = SeededGenerators((3, 5, 7))
    >>> a = torch.rand(2, generator=g(torch.device("cpu"), 0, 4))
    >>> torch.equal(a, torch.rand(2, generator=g(torch.device("cpu"), 0, 4)))
    True
    """

    def __init__(self, multipliers: tuple[int, int, int]) -> None:
        self.multipliers = multipliers
        self._generators: dict[torch.device, torch.Generator] = {}

    def __call__(self, device: torch.device, seed: int, count: int) -> torch.Generator:
        gen = self._generators.get(device)
        if gen is None:
            gen = self._generators[device] = torch.Generator(device=device)
        gen.manual_seed(mix_seed(seed, rank(), count, self.multipliers))
        return gen


def network_denoiser(
    adapter: Any, schedule: Any, net: nn.Module, cond: Any, who: str
) -> Callable[[Tensor, Any], Tensor]:
    """``denoise(x, n)``: ``net``'s raw output at grid positions ``n`` (a python int or a (B,)
    tensor), the condition prepared once, the output's shape checked (naming ``who``)."""
    from ..adapter import check_denoiser_output

    prepared = adapter.prepare_condition(net, cond)

    def denoise(x: Tensor, n: Any) -> Tensor:
        n = torch.as_tensor(n, device=x.device)
        if n.ndim == 0:
            n = n.expand(x.shape[0])
        t = schedule.t_model(n, device=x.device, dtype=x.dtype)  # (B,)
        return check_denoiser_output(x, adapter.denoise_prepared(net, x, t, prepared), who)

    return denoise


def teacher_denoiser(
    adapter: Any,
    schedule: Any,
    teacher: nn.Module,
    cond: Any,
    guidance_scale: float | None,
    uncond: Callable[[Any], Any] | None,
) -> Callable[[Tensor, Any], Tensor]:
    """The teacher's :func:`network_denoiser`, with classifier-free guidance when
    ``guidance_scale`` is set (``uncond(cond)`` builds the unconditional condition)."""
    from ..sampling.solvers import guided

    fn = network_denoiser(adapter, schedule, teacher, cond, "teacher")
    if guidance_scale is None:
        return fn
    if uncond is None:
        raise InvalidValue("uncond", "a callable when guidance_scale is set", "None")
    un = network_denoiser(adapter, schedule, teacher, uncond(cond), "teacher (unconditional)")
    return guided(fn, un, guidance_scale)


def check_uncond(guidance_scale: float | None, uncond: Any) -> None:
    """A distiller with ``guidance_scale`` needs ``uncond`` (``InvalidValue`` otherwise).

    >>> check_uncond(2.0, None)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: uncond: expected a callable building the unconditional \
cond when guidance_scale=2.0, got None
    """
    if guidance_scale is not None and uncond is None:
        raise InvalidValue(
            "uncond",
            f"a callable building the unconditional cond when guidance_scale={guidance_scale}",
            "None",
        )


def check_positions(config: Any) -> None:
    """Validate (and, frozen dataclass or not, normalise to a tuple) ``config.positions``:
    ``None`` or ``config.nfe`` strictly decreasing ints >= 1 (JSON gives lists)."""
    positions = config.positions
    if positions is None:
        return
    if not isinstance(positions, (tuple, list)):
        raise InvalidType("positions", "None or a tuple of ints", type(positions).__name__)
    object.__setattr__(config, "positions", tuple(positions))  # configs compare equal
    for i, p in enumerate(config.positions):
        if isinstance(p, bool) or not isinstance(p, int) or p < 1:
            raise InvalidValue(f"positions[{i}]", "an int >= 1", repr(p))
    if len(config.positions) != config.nfe:
        raise InvalidValue(
            "positions", f"{config.nfe} position(s) (nfe={config.nfe})", repr(config.positions)
        )
    if any(b >= a for a, b in zip(config.positions, config.positions[1:])):
        raise InvalidValue(
            "positions", "strictly decreasing positions (largest first)", repr(config.positions)
        )


class ConfigDict:
    """``to_dict`` / ``from_dict`` of a frozen config dataclass with an optional ``positions``
    tuple (JSON-ready; unknown keys are an error, naming the fields).

    >>> from policyprune.distill import TrajectoryConfig
    >>> c = TrajectoryConfig(nfe=1, positions=(95,))
    >>> c.to_dict()["positions"], TrajectoryConfig.from_dict(c.to_dict()) == c
    ([95], True)
    >>> TrajectoryConfig.from_dict({"nfe": 2, "skip": 3})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: TrajectoryConfig: expected fields among [...], got ['skip']
    """

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``positions`` as a list)."""
        import dataclasses

        out = dataclasses.asdict(self)  # type: ignore[call-overload]
        if out.get("positions") is not None:
            out["positions"] = list(out["positions"])
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Any:
        """Inverse of :meth:`to_dict`."""
        import dataclasses

        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - names)
        if unknown:
            raise InvalidValue(cls.__name__, f"fields among {sorted(names)}", repr(unknown))
        return cls(**data)


def check_batch(batch: Any) -> tuple[Tensor, Any]:
    """``(batch["action"], batch["cond"])`` of a distillation batch, checked: a dict with a float
    ``action`` tensor (B, ...) and a ``cond`` dict.

    >>> check_batch({"cond": {}})
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: batch: expected a dict with keys 'action' and 'cond', got ['cond']
    """
    if not isinstance(batch, Mapping) or "action" not in batch or "cond" not in batch:
        got = sorted(batch) if isinstance(batch, Mapping) else type(batch).__name__
        raise InvalidValue("batch", "a dict with keys 'action' and 'cond'", repr(got))
    x0, cond = batch["action"], batch["cond"]
    if not isinstance(x0, Tensor) or x0.ndim < 2 or not x0.is_floating_point():
        got = tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__
        raise InvalidValue("batch['action']", "a float tensor (B, *action_shape)", repr(got))
    if not isinstance(cond, Mapping):
        raise InvalidType("batch['cond']", "a dict", type(cond).__name__)
    return x0, cond


def save_distiller(
    distiller: Any, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None
) -> None:
    """Write ``distiller.state_dict()`` (and the optimizer's) to the checkpoint directory
    ``path`` (:func:`policyprune.checkpoint.save_state`: atomic, no pickle; no RNG states:
    :func:`policyprune.train.fit` keeps those)."""
    from ..checkpoint import save_state

    objects: dict[str, Any] = {"distiller": distiller}
    if optimizer is not None:
        objects["optimizer"] = optimizer
    save_state(path, objects, rng=False)


def load_distiller(
    distiller: Any, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None
) -> None:
    """Restore :func:`save_distiller`'s directory, or the distiller of a ``fit`` checkpoint saved
    with ``state={"distiller": d}`` (and the optimizer state, when given)."""
    from ..checkpoint import load_state

    objects: dict[str, Any] = {"distiller": distiller}
    if optimizer is not None:
        objects["optimizer"] = optimizer
    load_state(path, objects, rng=False, strict=False)


__all__ = [
    "ConfigDict",
    "SeededGenerators",
    "check_uncond",
    "network_denoiser",
    "teacher_denoiser",
    "check_batch",
    "check_positions",
    "eval_mode",
    "load_distiller",
    "mix_seed",
    "rank",
    "save_distiller",
    "unwrap",
    "world_size",
]
