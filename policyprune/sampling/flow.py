"""Flow-matching (rectified-flow) schedules: the teacher predicts a velocity on straight paths.

A flow-matching policy (pi0 / pi0.5, SmolVLA, GR00T, flow-matching DiT policies) is trained on
the straight interpolation between the clean action ``x0`` and Gaussian noise, and predicts the
path's velocity. With the *noise level* ``sigma`` in [0, 1] (0: data, 1: noise):

``x = (1 - sigma) x0 + sigma noise``, ``dx/dsigma = noise - x0``.

Two time conventions name the same path (``time_convention``):

* ``"noise_at_1"`` (pi0, SmolVLA, diffusers' ``FlowMatchEulerDiscreteScheduler``):
  ``t = sigma``, ``x_t = t noise + (1 - t) x0``, ``v = noise - x0``; sampling runs t 1 -> 0;
* ``"data_at_1"`` (the original flow-matching / rectified-flow papers): ``t = 1 - sigma``,
  ``x_t = t x0 + (1 - t) noise``, ``v = x0 - noise``; sampling runs t 0 -> 1.

The network is fed ``time_scale * t`` (1 by default; some policies take ``t * 1000``).

Positions follow :class:`~policyprune.sampling.schedules.Schedule`: position 0 is the clean
action (``sigma = 0``), position ``num_steps`` is pure noise (``sigma = 1``), and the noise
levels in between are uniform, ``sigma_n = n / N``, or shifted as Stable Diffusion 3
(``shift``: ``sigma -> shift sigma / (1 + (shift - 1) sigma)``, more steps at high noise for
``shift > 1``).

Example:
    >>> s = FlowSchedule(10)
    >>> s.sigma_value(0), s.sigma_value(10), s.t_value(5)
    (0.0, 1.0, 0.5)
    >>> FlowSchedule(4, time_convention="data_at_1").t_value(4)
    0.0
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ..errors import check_choice, check_int, check_real
from .schedules import Positions, Schedule, _check_dict

#: The accepted ``time_convention`` values (see the module docstring).
TIME_CONVENTIONS = ("noise_at_1", "data_at_1")


def shift_sigmas(sigmas: Tensor, shift: float) -> Tensor:
    """Stable Diffusion 3's time shift ``shift s / (1 + (shift - 1) s)`` of noise levels in [0, 1].

    It keeps 0 and 1 fixed and is increasing; ``shift = 1`` is the identity.

    >>> shift_sigmas(torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64), 3.0).tolist()
    [0.0, 0.75, 1.0]
    """
    return shift * sigmas / (1.0 + (shift - 1.0) * sigmas)


class FlowSchedule(Schedule):
    """A flow-matching schedule on ``num_steps`` noise levels; the teacher outputs a velocity.

    Args:
        num_steps: noisy grid positions (the teacher's sampling steps: pi0 / SmolVLA use 10).
        time_convention: ``"noise_at_1"`` (``x_t = t noise + (1 - t) x0``, ``v = noise - x0``)
            or ``"data_at_1"`` (``x_t = t x0 + (1 - t) noise``, ``v = x0 - noise``).
        time_scale: factor on the time fed to the network (``1.0``; ``1000.0`` for policies
            that embed ``t * 1000``).
        shift: Stable Diffusion 3's grid shift (1.0: uniform noise levels).

    The solvers step the ODE in the noise level ``sigma`` (:attr:`sigmas`), where
    ``dx/dsigma = noise - x0`` (:meth:`derivative` of the network's velocity); ``x0`` and the
    noise follow from ``(x, v)`` exactly: ``x0 = x - sigma dx/dsigma``,
    ``noise = x + (1 - sigma) dx/dsigma`` (:meth:`predict`). The consistency boundary time is
    ``sigma`` (scaled by ``time_scale = 10`` in the boundary scalings, as for the other kinds).

    >>> s = FlowSchedule(10, time_scale=1000.0)
    >>> s.t_value(10), s.noise_values(5)
    (1000.0, (0.5, 0.5))
    >>> FlowSchedule(10, time_convention="noise_at_0")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: time_convention: expected one of ['noise_at_1', \
'data_at_1'], got 'noise_at_0'
    """

    kind = "flow"
    steps_name = "num_steps"

    def __init__(
        self,
        num_steps: int = 10,
        time_convention: str = "noise_at_1",
        time_scale: float = 1.0,
        shift: float = 1.0,
    ) -> None:
        self._num_steps = int(check_int("num_steps", num_steps, low=1))  # type: ignore[arg-type]
        self.time_convention: str = check_choice(
            "time_convention", time_convention, TIME_CONVENTIONS
        )
        self.time_scale = float(check_real("time_scale", time_scale, low=0, low_open=True))  # type: ignore[arg-type]
        self.shift = float(check_real("shift", shift, low=0, low_open=True))  # type: ignore[arg-type]
        n = self._num_steps
        s = torch.arange(n + 1, dtype=torch.float64) / n  # (N+1,) uniform in [0, 1]
        if self.shift != 1.0:
            s = shift_sigmas(s, self.shift)
        s[0], s[-1] = 0.0, 1.0  # the ends exactly, whatever the rounding of the shift
        #: (N+1,) noise levels, 0 (clean) .. 1 (pure noise), increasing.
        self.sigmas = s
        self._sigma_values = tuple(s.tolist())  # python floats, see Schedule._index
        self._one_minus = tuple(1.0 - v for v in self._sigma_values)
        # d x / d sigma = sign * v: +1 when v = noise - x0, -1 when v = x0 - noise
        self.sign = 1.0 if self.time_convention == "noise_at_1" else -1.0

    def with_steps(self, num_steps: int) -> FlowSchedule:
        """The same schedule family (convention, time scale, shift) on ``num_steps`` levels.

        >>> FlowSchedule(10, shift=3.0).with_steps(4).sigmas.tolist()[:2]
        [0.0, 0.5]
        """
        return FlowSchedule(num_steps, self.time_convention, self.time_scale, self.shift)

    # ---- interface -----------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        return self._num_steps

    def sigma_value(self, n: int) -> float:
        """The noise level at position ``n`` (0.0 clean, 1.0 pure noise).

        >>> FlowSchedule(4).sigma_value(1)
        0.25
        """
        self._check_n(n)
        return self._sigma_values[n]

    def time(self, n: int) -> float:
        """The convention's time ``t`` at position ``n``, before ``time_scale``.

        >>> FlowSchedule(4).time(1), FlowSchedule(4, time_convention="data_at_1").time(1)
        (0.25, 0.75)
        """
        s = self.sigma_value(n)
        return s if self.sign > 0 else 1.0 - s

    def t_value(self, n: int) -> float:
        return self.time(n) * self.time_scale

    def t_model(
        self,
        n: Positions,
        device: torch.device | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> Tensor:
        n = torch.as_tensor(n, device=device).long()
        s = self.sigmas.to(device=n.device, dtype=torch.float64)[n]  # (B,)
        t = s if self.sign > 0 else 1.0 - s
        return (t * self.time_scale).to(dtype)  # (B,) float network times

    def sigma(self, n: Positions, like: Tensor) -> Tensor | float:
        """The noise level at positions ``n`` broadcast like ``like`` (a float for an int)."""
        return self._index(self.sigmas, self._sigma_values, n, like)

    def _noise_coeffs(self, n: Positions, like: Tensor) -> tuple[Tensor | float, Tensor | float]:
        if isinstance(n, int):
            return self._one_minus[n], self._sigma_values[n]
        s = self.sigma(n, like)
        return 1.0 - s, s

    def noise_values(self, n: int) -> tuple[float, float]:
        s = self.sigma_value(n)
        return self._one_minus[n], s

    def init_noise_scale(self, n: int) -> float:
        return 1.0  # the flow's prior is N(0, I), whatever position sampling starts from

    def derivative(self, v: Tensor) -> Tensor:
        """``dx/dsigma`` of a network velocity ``v`` (``v`` or ``-v`` by the convention).

        >>> FlowSchedule(2, time_convention="data_at_1").derivative(torch.ones(1)).item()
        -1.0
        """
        return v if self.sign > 0 else -v

    def velocity(self, x0: Tensor, noise: Tensor) -> Tensor:
        """The conditional velocity target of flow-matching training for ``(x0, noise)``.

        >>> FlowSchedule(2).velocity(torch.zeros(1), torch.ones(1)).item()
        1.0
        """
        return self.derivative(noise - x0)

    def x0_coeffs(self, n: int) -> tuple[float, float]:
        """``(a, b)`` with ``x0 = a x + b v`` at position ``n``, python floats.

        >>> FlowSchedule(4).x0_coeffs(1), FlowSchedule(4, time_convention="data_at_1").x0_coeffs(1)
        ((1.0, -0.25), (1.0, 0.25))
        """
        return 1.0, -self.sign * self.sigma_value(n)

    def eps_coeffs(self, n: int) -> tuple[float, float]:
        """``(a, b)`` with ``noise = a x + b v`` at position ``n``, python floats.

        >>> FlowSchedule(4).eps_coeffs(1)
        (1.0, 0.75)
        """
        return 1.0, self.sign * (1.0 - self.sigma_value(n))

    def predict(self, v: Tensor, x: Tensor, n: Positions) -> tuple[Tensor, Tensor]:
        """``(x0, noise)`` implied by a velocity ``v`` at ``x`` and positions ``n``.

        >>> s = FlowSchedule(4)
        >>> x0, e = torch.tensor([2.0]), torch.tensor([-1.0])
        >>> [t.item() for t in s.predict(s.velocity(x0, e), s.add_noise(x0, e, 1), 1)]
        [2.0, -1.0]
        """
        d = self.derivative(v)  # (B, ...) dx/dsigma
        a, s = self._noise_coeffs(n, x)
        return x - s * d, x + a * d

    def to_x0(self, model_out: Tensor, x_t: Tensor, n: Positions) -> Tensor:
        return self.predict(model_out, x_t, n)[0]

    def boundary_time(self, n: Positions, dtype: torch.dtype = torch.float64) -> Tensor:
        n = torch.as_tensor(n).long()
        return self.sigmas.to(device=n.device, dtype=dtype)[n]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings; :meth:`from_dict` reads them back.

        >>> s = FlowSchedule(10, "data_at_1", 1000.0, shift=3.0)
        >>> torch.equal(FlowSchedule.from_dict(s.to_dict()).sigmas, s.sigmas)
        True
        """
        return {
            "type": "FlowSchedule",
            "num_steps": self.num_steps,
            "time_convention": self.time_convention,
            "time_scale": self.time_scale,
            "shift": self.shift,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlowSchedule:
        """The schedule of :meth:`to_dict` settings (checked as the constructor checks)."""
        _check_dict(data, "FlowSchedule", ("num_steps", "time_convention", "time_scale", "shift"))
        return cls(data["num_steps"], data["time_convention"], data["time_scale"], data["shift"])

    def __repr__(self) -> str:
        return (
            f"FlowSchedule(num_steps={self.num_steps}, "
            f"time_convention={self.time_convention!r}, time_scale={self.time_scale}, "
            f"shift={self.shift})"
        )


__all__ = ["TIME_CONVENTIONS", "FlowSchedule", "shift_sigmas"]
