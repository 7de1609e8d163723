"""Noise schedules: discrete DDPM (DP-T) and continuous EDM sigma grids (MDT-V, MoDE).

Both kinds implement one interface (:class:`Schedule`) on a grid of *positions*
``n = 0 .. num_steps``, so the distiller, the solvers and the samplers are generic:

* position ``0`` is the clean action (``alpha_bar = 1`` / ``sigma = 0``); it is the consistency
  boundary, where ``c_skip = 1`` and ``c_out = 0`` exactly, and the network is never evaluated there;
* positions ``1 .. num_steps`` are the teacher's noise levels in increasing order: DDPM timestep
  ``n - 1`` (so position 100 is timestep 99 of a 100-step DP-T teacher), or the ``n``-th smallest
  EDM sigma.

A solver grid with skip interval ``k`` is the positions ``0, k, 2k, .., num_steps``
(:meth:`Schedule.grid`). For a 100-step DDPM and ``k = 10`` its noisy points are timesteps
9, 19, .., 99: the "trailing" spacing (LCM's DDIM solver grid), which starts sampling at the
noisiest timestep instead of timestep 90 as diffusers' default "leading" spacing does.

Interface: :meth:`~Schedule.t_model` (the time fed to the network), :meth:`~Schedule.add_noise`,
:meth:`~Schedule.to_x0` (teacher output -> x0), :meth:`~Schedule.boundary_scalings` and the
python-float forms samplers bake into exported graphs (``*_coeffs``, :meth:`~Schedule.t_value`).

Example:
    >>> s = DiscreteSchedule.make(100, "squaredcos_cap_v2")
    >>> s.grid(10)[:3], s.t_value(s.grid(10)[-1])
    ([0, 10, 20], 99)
    >>> e = EDMSchedule.exponential(10, sigma_min=0.001, sigma_max=80.0)
    >>> round(e.sigma_value(10), 3), e.sigma_value(0)
    (80.0, 0.0)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from ..adapter import TimeKind
from ..errors import InvalidValue

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")

Positions = Tensor | int


# ---- beta helpers (diffusers' formulas, computed in float64 by default) ----------------------
def linear_betas(
    num_train_timesteps: int,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``linspace(beta_start, beta_end, T)`` (diffusers ``beta_schedule="linear"``).

    >>> linear_betas(3, 0.1, 0.3).tolist()
    [0.1, 0.2, 0.3]
    """
    return torch.linspace(beta_start, beta_end, num_train_timesteps, dtype=dtype)


def scaled_linear_betas(
    num_train_timesteps: int,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """``linspace(sqrt(beta_start), sqrt(beta_end), T) ** 2`` (diffusers ``"scaled_linear"``).

    >>> [round(b, 6) for b in scaled_linear_betas(2, 0.01, 0.04).tolist()]
    [0.01, 0.04]
    """
    return torch.linspace(beta_start**0.5, beta_end**0.5, num_train_timesteps, dtype=dtype) ** 2


def squaredcos_cap_v2_betas(
    num_train_timesteps: int, max_beta: float = 0.999, dtype: torch.dtype = torch.float64
) -> Tensor:
    """Glide's cosine schedule (diffusers ``"squaredcos_cap_v2"``, DP-T's default).

    ``beta_i = min(1 - abar((i+1)/T) / abar(i/T), max_beta)`` with
    ``abar(t) = cos((t + 0.008) / 1.008 * pi / 2) ** 2``.

    >>> squaredcos_cap_v2_betas(100)[-1].item()
    0.999
    """

    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    t = num_train_timesteps
    betas = [min(1 - abar((i + 1) / t) / abar(i / t), max_beta) for i in range(t)]
    return torch.tensor(betas, dtype=dtype)


def make_betas(
    beta_schedule: str,
    num_train_timesteps: int,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Betas by diffusers' schedule name (``linear``, ``scaled_linear``, ``squaredcos_cap_v2``).

    >>> make_betas("linear", 4).shape
    torch.Size([4])
    """
    _check_int("num_train_timesteps", num_train_timesteps, 1)
    if beta_schedule == "linear":
        return linear_betas(num_train_timesteps, beta_start, beta_end, dtype)
    if beta_schedule == "scaled_linear":
        return scaled_linear_betas(num_train_timesteps, beta_start, beta_end, dtype)
    if beta_schedule == "squaredcos_cap_v2":
        return squaredcos_cap_v2_betas(num_train_timesteps, dtype=dtype)
    raise ValueError(
        f"beta_schedule: expected one of {list(BETA_SCHEDULES)}, got {beta_schedule!r}"
    )


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def lcm_boundary_scalings(tau: Tensor, sigma_data: float) -> tuple[Tensor, Tensor]:
    """``c_skip = sd^2 / (tau^2 + sd^2)``, ``c_out = tau / sqrt(tau^2 + sd^2)`` (LCM's form).

    ``tau`` is the scaled time; ``tau = 0`` gives exactly ``(1, 0)``. ``c_out -> 1`` for large
    ``tau``, so the network output is read as an x0 prediction.

    >>> [c.item() for c in lcm_boundary_scalings(torch.zeros(()), 0.5)]
    [1.0, 0.0]
    """
    sd2 = sigma_data**2
    return sd2 / (tau**2 + sd2), tau / torch.sqrt(tau**2 + sd2)


def _as_float64(values: Tensor | Sequence[float]) -> Tensor:
    # python lists straight to float64 (as_tensor would round them through float32 first)
    if isinstance(values, Tensor):
        return values.detach().to("cpu", torch.float64)
    return torch.as_tensor(values, dtype=torch.float64)


def _broadcast(values: Tensor, like: Tensor) -> Tensor:
    """(B,) -> (B, 1, .., 1) in ``like``'s dtype and device."""
    return values.to(device=like.device, dtype=like.dtype).reshape((-1,) + (1,) * (like.ndim - 1))


class Schedule:
    """Common interface of discrete and continuous schedules (see the module docstring).

    ``n`` arguments are positions: an ``int`` or a (B,) integer tensor.
    """

    kind: ClassVar[TimeKind]
    #: name of the number of steps in error messages ("num_train_timesteps" / "num_steps").
    steps_name: ClassVar[str]
    #: default ``time_scale`` of the boundary scalings.
    default_time_scale: ClassVar[float] = 10.0
    default_sigma_data: float = 0.5

    @property
    def num_steps(self) -> int:
        """Number of noisy positions (1 .. num_steps); the grid has ``num_steps + 1``."""
        raise NotImplementedError

    # ---- grid ----------------------------------------------------------------------------
    def check_skip(self, skip: int) -> int:
        """Raise unless ``skip`` is a positive divisor of :attr:`num_steps`."""
        if isinstance(skip, bool) or not isinstance(skip, int) or skip < 1:
            raise ValueError(f"`skip={skip!r}`: expected an int >= 1, got {skip!r}")
        if self.num_steps % skip:
            raise ValueError(
                f"`skip={skip}`: must divide {self.steps_name}={self.num_steps}, got {skip}"
            )
        return skip

    def grid(self, skip: int = 1) -> list[int]:
        """Solver grid positions ``[0, k, 2k, .., num_steps]`` (0 = the clean boundary).

        >>> DiscreteSchedule.make(100).grid(25)
        [0, 25, 50, 75, 100]
        """
        self.check_skip(skip)
        return list(range(0, self.num_steps + 1, skip))

    def sampling_positions(self, nfe: int, skip: int = 1) -> list[int]:
        """``nfe`` noisy grid positions, largest first, evenly spread over the grid.

        >>> DiscreteSchedule.make(100).sampling_positions(4, skip=10)
        [100, 80, 50, 30]
        """
        points = self.grid(skip)[1:]
        m = len(points)
        if isinstance(nfe, bool) or not isinstance(nfe, int) or not 1 <= nfe <= m:
            raise ValueError(
                f"nfe: expected an int in [1, {m}] (the noisy points of the grid with "
                f"skip={skip} over {self.steps_name}={self.num_steps}), got {nfe!r}"
            )
        return [points[m - 1 - (i * m) // nfe] for i in range(nfe)]

    # ---- per-position values -------------------------------------------------------------
    def t_value(self, n: int) -> float | int:
        """The time fed to the network at position ``n`` (python number)."""
        raise NotImplementedError

    def t_model(
        self,
        n: Positions,
        device: torch.device | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> Tensor:
        """The network time input at positions ``n``: (B,) int64 timesteps / ``dtype`` sigmas.

        Position 0 is never evaluated (``c_out(0) = 0``); it maps to a safe in-range value
        (timestep 0 / the smallest sigma) so batched calls stay finite.
        """
        raise NotImplementedError

    def add_noise(self, x0: Tensor, noise: Tensor, n: Positions) -> Tensor:
        """The noisy sample at position ``n``: (B, ...)."""
        a, b = self._noise_coeffs(n, x0)
        return a * x0 + b * noise

    def to_x0(self, model_out: Tensor, x_t: Tensor, n: Positions) -> Tensor:
        """The x0 estimate of a teacher output at position ``n >= 1``: (B, ...)."""
        raise NotImplementedError

    def boundary_time(self, n: Positions, dtype: torch.dtype = torch.float64) -> Tensor:
        """The unscaled boundary time ``u(n)`` (0 at the clean position), on ``n``'s device."""
        raise NotImplementedError

    def boundary_scalings(
        self,
        n: Positions,
        sigma_data: float = 0.5,
        time_scale: float | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> tuple[Tensor, Tensor]:
        """``(c_skip, c_out)`` at ``n`` for ``f = c_skip x + c_out F`` (float64).

        LCM's form at scaled time ``tau = time_scale * u(n)``; ``(1, 0)`` exactly at ``n = 0``.

        >>> s = DiscreteSchedule.make(100)
        >>> [c.item() for c in s.boundary_scalings(0)]
        [1.0, 0.0]
        """
        scale = self.default_time_scale if time_scale is None else time_scale
        return lcm_boundary_scalings(scale * self.boundary_time(n, dtype), sigma_data)

    def boundary_values(
        self, n: int, sigma_data: float = 0.5, time_scale: float | None = None
    ) -> tuple[float, float]:
        """:meth:`boundary_scalings` as python floats (for samplers)."""
        c_skip, c_out = self.boundary_scalings(n, sigma_data, time_scale)
        return float(c_skip), float(c_out)

    def noise_values(self, n: int) -> tuple[float, float]:
        """``(a, b)`` with ``x_n = a * x0 + b * noise`` as python floats."""
        raise NotImplementedError

    def init_noise_scale(self, n: int) -> float:
        """Scale of the initial noise at the top position (DDPM: 1, EDM: sigma)."""
        raise NotImplementedError

    def _noise_coeffs(self, n: Positions, like: Tensor) -> tuple[Tensor | float, Tensor | float]:
        raise NotImplementedError

    def _index(
        self, table: Tensor, values: tuple[float, ...], n: Positions, like: Tensor
    ) -> Tensor | float:
        # An int position reads the python-float mirror ``values`` of ``table``: under
        # torch.export, ``float(table[n])`` would become a data-dependent scalar
        # (``_local_scalar_dense``), and ``math.sqrt`` of it has no ONNX lowering.
        if isinstance(n, int):
            return values[n]
        # the table in the sample's dtype on its device (no float64 on devices lacking it)
        return _broadcast(table.to(device=like.device, dtype=like.dtype)[n.to(like.device)], like)

    def _check_n(self, n: Positions) -> None:
        if isinstance(n, int) and not 0 <= n <= self.num_steps:
            raise ValueError(f"n: expected a position in [0, {self.num_steps}], got {n}")


class DiscreteSchedule(Schedule):
    """A DDPM schedule given by ``alphas_cumprod`` (T,), as diffusers' ``DDPMScheduler``.

    Args:
        alphas_cumprod: (T,) cumulative products of ``1 - beta``, decreasing, in (0, 1].
        prediction_type: what the teacher predicts: ``epsilon``, ``sample`` (x0) or
            ``v_prediction``.
        clip_sample: clamp x0 estimates to ``[-clip_sample, clip_sample]`` (diffusers'
            ``clip_sample=True`` with ``clip_sample_range``), or ``None``.

    Clipping matters for DP-T: its teachers are trained and sampled with diffusers'
    ``clip_sample=True`` (the diffusers default), and at timestep 99 of the cosine schedule
    (``alpha_bar ~ 2e-7``) an epsilon teacher's unclipped x0 estimate is its error amplified
    ~2000x, enough to make distillation diverge. Pass ``clip_sample=1.0`` (or use
    :meth:`from_scheduler`, which reads it); the default here is ``None`` (no clipping).

    Position ``n >= 1`` is timestep ``n - 1``; position 0 is clean (``alpha_bar = 1``). The
    boundary time is ``u(n) = n`` (DDPM steps from clean data), scaled by ``time_scale = 10``
    as LCM does; LCM puts the boundary at timestep 0, we put it one step lower, at the clean
    point itself, where the identity is exact.

    >>> s = DiscreteSchedule.make(100, "squaredcos_cap_v2")
    >>> s.num_train_timesteps, s.prediction_type
    (100, 'epsilon')
    """

    kind = "discrete"
    steps_name = "num_train_timesteps"

    def __init__(
        self,
        alphas_cumprod: Tensor | Sequence[float],
        prediction_type: str = "epsilon",
        clip_sample: float | None = None,
    ) -> None:
        ac = _as_float64(alphas_cumprod)
        if ac.ndim != 1 or ac.numel() < 1:
            raise ValueError(
                f"alphas_cumprod: expected a 1-D tensor (T,), got shape {tuple(ac.shape)}"
            )
        if not bool(((ac > 0) & (ac <= 1)).all()) or bool((ac[1:] > ac[:-1]).any()):
            raise ValueError(
                "alphas_cumprod: expected non-increasing values in (0, 1], "
                f"got min {ac.min().item():.3g}, max {ac.max().item():.3g}"
            )
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(
                f"prediction_type: expected one of {list(PREDICTION_TYPES)}, got {prediction_type!r}"
            )
        if clip_sample is not None and not (
            isinstance(clip_sample, (int, float)) and clip_sample > 0
        ):
            raise ValueError(f"clip_sample: expected None or a float > 0, got {clip_sample!r}")
        self.alphas_cumprod = ac  # (T,)
        self.prediction_type = prediction_type
        self.clip_sample = None if clip_sample is None else float(clip_sample)
        self._abar = torch.cat([ac.new_ones(1), ac])  # (T+1,): position 0 is clean
        self._abar_values = tuple(self._abar.tolist())  # python floats, see Schedule._index

    @classmethod
    def from_betas(cls, betas: Tensor | Sequence[float], **kwargs: Any) -> DiscreteSchedule:
        """From (T,) betas: ``alphas_cumprod = cumprod(1 - betas)``.

        >>> DiscreteSchedule.from_betas([0.5, 0.5]).alphas_cumprod.tolist()
        [0.5, 0.25]
        """
        b = torch.as_tensor(betas, dtype=torch.float64)
        return cls(torch.cumprod(1.0 - b, dim=0), **kwargs)

    @classmethod
    def make(
        cls,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        beta_start: float = 1e-4,
        beta_end: float = 0.02,
        prediction_type: str = "epsilon",
        clip_sample: float | None = None,
    ) -> DiscreteSchedule:
        """From diffusers-style arguments (defaults: DP-T's 100-step cosine epsilon teacher;
        DP-T also needs ``clip_sample=1.0``, see the class docstring).

        >>> DiscreteSchedule.make(10, "linear").num_steps
        10
        """
        betas = make_betas(beta_schedule, num_train_timesteps, beta_start, beta_end)
        return cls.from_betas(betas, prediction_type=prediction_type, clip_sample=clip_sample)

    @classmethod
    def from_scheduler(cls, scheduler: Any) -> DiscreteSchedule:
        """From a diffusers-style scheduler object, by duck typing (diffusers is not needed).

        Reads ``scheduler.alphas_cumprod`` and ``scheduler.config``'s ``prediction_type``,
        ``num_train_timesteps`` and (optional) ``clip_sample`` / ``clip_sample_range``; the
        config may be an object or a mapping.

        >>> from types import SimpleNamespace as NS
        >>> sch = NS(alphas_cumprod=torch.tensor([0.9, 0.5]),
        ...          config=NS(prediction_type="epsilon", num_train_timesteps=2))
        >>> DiscreteSchedule.from_scheduler(sch).num_train_timesteps
        2
        """
        ac = getattr(scheduler, "alphas_cumprod", None)
        config = getattr(scheduler, "config", None)
        if ac is None or config is None:
            raise TypeError(
                "scheduler: expected an object with `alphas_cumprod` and `config` "
                f"(a diffusers-style scheduler), got {type(scheduler).__name__}"
            )

        def read(name: str, default: Any = ...) -> Any:
            if isinstance(config, Mapping):
                value = config.get(name, default)
            else:
                value = getattr(config, name, default)
            if value is ...:
                raise TypeError(f"scheduler.config: missing `{name}`")
            return value

        ac = torch.as_tensor(ac)
        t = read("num_train_timesteps")
        if ac.ndim != 1 or ac.shape[0] != t:
            raise ValueError(
                f"scheduler.alphas_cumprod: expected shape ({t},) "
                f"(config.num_train_timesteps), got {tuple(ac.shape)}"
            )
        clip = float(read("clip_sample_range", 1.0)) if read("clip_sample", False) else None
        return cls(ac, prediction_type=read("prediction_type"), clip_sample=clip)

    # ---- interface -----------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        return int(self.alphas_cumprod.shape[0])

    @property
    def num_train_timesteps(self) -> int:
        """T, the number of DDPM timesteps (0 .. T-1)."""
        return self.num_steps

    def alpha_bar(self, n: int) -> float:
        """``alpha_bar`` at position ``n`` (1.0 at the clean position 0).

        >>> DiscreteSchedule.make(100).alpha_bar(0)
        1.0
        """
        self._check_n(n)
        return self._abar_values[n]

    def t_value(self, n: int) -> int:
        self._check_n(n)
        return max(n - 1, 0)

    def t_model(
        self,
        n: Positions,
        device: torch.device | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> Tensor:
        n = torch.as_tensor(n, device=device)
        return (n.long() - 1).clamp(min=0)  # (B,) int64 DDPM timesteps

    def _noise_coeffs(self, n: Positions, like: Tensor) -> tuple[Tensor | float, Tensor | float]:
        abar = self._index(self._abar, self._abar_values, n, like)
        if isinstance(abar, float):
            return math.sqrt(abar), math.sqrt(1.0 - abar)
        return abar.sqrt(), (1.0 - abar).sqrt()

    def noise_values(self, n: int) -> tuple[float, float]:
        abar = self.alpha_bar(n)
        return math.sqrt(abar), math.sqrt(1.0 - abar)

    def init_noise_scale(self, n: int) -> float:
        return 1.0  # DDPM samplers start from N(0, I), as the teacher's sampler does

    def x0_coeffs(self, n: int) -> tuple[float, float]:
        """``(a, b)`` with ``x0 = a * x_t + b * out`` (before clipping), python floats.

        >>> DiscreteSchedule.make(100, prediction_type="sample").x0_coeffs(5)
        (0.0, 1.0)
        """
        sa, sb = self.noise_values(n)
        if self.prediction_type == "epsilon":
            return 1.0 / sa, -sb / sa
        if self.prediction_type == "sample":
            return 0.0, 1.0
        return sa, -sb  # v_prediction

    def eps_coeffs(self, n: int) -> tuple[float, float]:
        """``(a, b)`` with ``eps = a * x_t + b * out``, python floats (``n >= 1``).

        >>> DiscreteSchedule.make(100).eps_coeffs(5)
        (0.0, 1.0)
        """
        sa, sb = self.noise_values(n)
        if self.prediction_type == "epsilon":
            return 0.0, 1.0
        if self.prediction_type == "sample":
            return 1.0 / sb, -sa / sb
        return sb, sa  # v_prediction

    def predict(
        self,
        model_out: Tensor,
        x_t: Tensor,
        n: Positions,
        clipped_eps: bool = False,
        clip: Callable[[Tensor], Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``(x0, eps)`` implied by a teacher output at ``n >= 1``; x0 clipped when
        ``clip_sample`` is set.

        ``clipped_eps=False`` (default, diffusers' DDIM default): eps is the one implied by the
        *unclipped* output, so where clipping binds ``x_t != a x0 + b eps``. ``True`` (diffusers'
        ``use_clipped_model_output=True``): eps is re-derived from the clipped x0,
        ``eps = (x_t - a x0) / b``, so the pair is consistent with ``x_t`` again. Without
        clipping (or where it does not bind) both give the same numbers.

        ``clip``: how x0 is clipped where ``clip_sample`` is set (default :meth:`clip`, a clamp;
        a trainer may pass a clamp with another gradient, e.g. straight-through).

        >>> s = DiscreteSchedule.make(100, clip_sample=1.0)
        >>> x, out = torch.full((1, 1), 0.5), torch.full((1, 1), -40.0)
        >>> x0, eps = s.predict(out, x, 50, clipped_eps=True)
        >>> x0.item(), round((s.noise_values(50)[0] * x0 + s.noise_values(50)[1] * eps).item(), 6)
        (1.0, 0.5)
        """
        sa, sb = self._noise_coeffs(n, x_t)
        if self.prediction_type == "epsilon":
            x0, eps = (x_t - sb * model_out) / sa, model_out
        elif self.prediction_type == "sample":
            x0, eps = model_out, (x_t - sa * model_out) / sb
        else:
            x0, eps = sa * x_t - sb * model_out, sb * x_t + sa * model_out
        if self.clip_sample is None:
            return x0, eps
        x0 = (clip or self.clip)(x0)
        if clipped_eps:
            # the eps that x_t and the clipped x0 imply (b > 0 at every noisy position)
            return x0, (x_t - sa * x0) / sb
        return x0, eps

    def to_x0(self, model_out: Tensor, x_t: Tensor, n: Positions) -> Tensor:
        return self.predict(model_out, x_t, n)[0]

    def clip(self, x0: Tensor) -> Tensor:
        """``x0`` clamped to ``[-clip_sample, clip_sample]`` when set."""
        if self.clip_sample is None:
            return x0
        return x0.clamp(-self.clip_sample, self.clip_sample)

    def boundary_time(self, n: Positions, dtype: torch.dtype = torch.float64) -> Tensor:
        return torch.as_tensor(n).to(dtype)  # DDPM steps from the clean action

    def __repr__(self) -> str:
        return (
            f"DiscreteSchedule(num_train_timesteps={self.num_steps}, "
            f"prediction_type={self.prediction_type!r}, clip_sample={self.clip_sample})"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (exact: floats round-trip); :meth:`from_dict` reads them back.

        >>> s = DiscreteSchedule.make(10, clip_sample=1.0)
        >>> torch.equal(DiscreteSchedule.from_dict(s.to_dict()).alphas_cumprod, s.alphas_cumprod)
        True
        """
        return {
            "type": "DiscreteSchedule",
            "alphas_cumprod": self.alphas_cumprod.tolist(),
            "prediction_type": self.prediction_type,
            "clip_sample": self.clip_sample,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DiscreteSchedule:
        """The schedule of :meth:`to_dict` settings (checked as the constructor checks)."""
        _check_dict(data, "DiscreteSchedule", ("alphas_cumprod", "prediction_type", "clip_sample"))
        return cls(data["alphas_cumprod"], data["prediction_type"], data["clip_sample"])


class EDMSchedule(Schedule):
    """A continuous EDM schedule on an explicit sigma grid; the teacher outputs denoised x0.

    Args:
        sigmas: the teacher's positive noise levels, ascending (positions 1 .. N).
        sigma_data: the data std of the teacher's preconditioning (also the default
            ``sigma_data`` of the student's boundary scalings).

    The EDM wrapper (MDT-V's / MoDE's ``GCDenoiser``) already applies ``c_skip/c_out/c_in``, so
    :meth:`to_x0` is the identity. Boundary time ``u(n) = sigma_n`` (0 at the clean position).
    Build grids with :meth:`karras` or :meth:`exponential` (MDT-V / MoDE: exponential,
    ``[0.001, 80]``, ``sigma_data = 0.5``, 10 steps).

    >>> EDMSchedule([0.1, 1.0]).sigmas.tolist()
    [0.0, 0.1, 1.0]
    """

    kind = "sigma"
    steps_name = "num_steps"

    def __init__(self, sigmas: Tensor | Sequence[float], sigma_data: float = 0.5) -> None:
        s = _as_float64(sigmas)
        if s.ndim != 1 or s.numel() < 1 or not bool((s > 0).all()) or bool((s[1:] <= s[:-1]).any()):
            raise ValueError(
                "sigmas: expected a 1-D tensor of increasing values > 0, "
                f"got {s.tolist() if s.numel() < 8 else tuple(s.shape)}"
            )
        if not (isinstance(sigma_data, (int, float)) and sigma_data > 0):
            raise ValueError(f"sigma_data: expected a float > 0, got {sigma_data!r}")
        self.sigmas = torch.cat([s.new_zeros(1), s])  # (N+1,): position 0 is clean
        self._sigma_values = tuple(self.sigmas.tolist())  # python floats, see Schedule._index
        self.sigma_data = float(sigma_data)
        self.default_sigma_data = self.sigma_data

    @classmethod
    def karras(
        cls,
        num_steps: int = 10,
        sigma_min: float = 0.002,
        sigma_max: float = 80.0,
        rho: float = 7.0,
        sigma_data: float = 0.5,
    ) -> EDMSchedule:
        """Karras et al.'s grid ``(max^(1/rho) + i/(N-1) (min^(1/rho) - max^(1/rho)))^rho``.

        >>> [round(v, 3) for v in EDMSchedule.karras(3, 0.002, 80.0).sigmas.tolist()]
        [0.0, 0.002, 2.515, 80.0]
        """
        cls._check_range(num_steps, sigma_min, sigma_max)
        ramp = torch.linspace(0, 1, num_steps, dtype=torch.float64)
        lo, hi = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
        desc = (hi + ramp * (lo - hi)) ** rho  # (N,) descending, as k-diffusion
        return cls(desc.flip(0), sigma_data=sigma_data)

    @classmethod
    def exponential(
        cls,
        num_steps: int = 10,
        sigma_min: float = 0.001,
        sigma_max: float = 80.0,
        sigma_data: float = 0.5,
    ) -> EDMSchedule:
        """Log-uniform grid ``exp(linspace(log max, log min, N))`` (MDT-V / MoDE).

        >>> [round(v, 3) for v in EDMSchedule.exponential(3, 0.01, 1.0).sigmas.tolist()]
        [0.0, 0.01, 0.1, 1.0]
        """
        cls._check_range(num_steps, sigma_min, sigma_max)
        desc = torch.linspace(
            math.log(sigma_max), math.log(sigma_min), num_steps, dtype=torch.float64
        ).exp()
        return cls(desc.flip(0), sigma_data=sigma_data)

    @staticmethod
    def _check_range(num_steps: int, sigma_min: float, sigma_max: float) -> None:
        _check_int("num_steps", num_steps, 1)
        if not 0 < sigma_min < sigma_max:
            raise ValueError(
                f"sigma_min, sigma_max: expected 0 < sigma_min < sigma_max, "
                f"got {sigma_min}, {sigma_max}"
            )

    # ---- interface -----------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        return int(self.sigmas.shape[0]) - 1

    @property
    def sigma_min(self) -> float:
        """Smallest positive sigma."""
        return self._sigma_values[1]

    @property
    def sigma_max(self) -> float:
        """Largest sigma."""
        return self._sigma_values[-1]

    def sigma_value(self, n: int) -> float:
        """Sigma at position ``n`` (0.0 at the clean position)."""
        self._check_n(n)
        return self._sigma_values[n]

    def t_value(self, n: int) -> float:
        return self.sigma_value(max(n, 1))

    def t_model(
        self,
        n: Positions,
        device: torch.device | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> Tensor:
        n = torch.as_tensor(n, device=device).long().clamp(min=1)
        return self.sigmas.to(device=n.device, dtype=dtype)[n]  # (B,) sigmas

    def _noise_coeffs(self, n: Positions, like: Tensor) -> tuple[Tensor | float, Tensor | float]:
        return 1.0, self._index(self.sigmas, self._sigma_values, n, like)

    def noise_values(self, n: int) -> tuple[float, float]:
        return 1.0, self.sigma_value(n)

    def init_noise_scale(self, n: int) -> float:
        return self.sigma_value(n)

    def sigma(self, n: Positions, like: Tensor) -> Tensor | float:
        """Sigma at positions ``n`` broadcast like ``like`` (a float for an int ``n``)."""
        return self._index(self.sigmas, self._sigma_values, n, like)

    def to_x0(self, model_out: Tensor, x_t: Tensor, n: Positions) -> Tensor:
        return model_out  # the EDM wrapper outputs the denoised action

    def boundary_time(self, n: Positions, dtype: torch.dtype = torch.float64) -> Tensor:
        n = torch.as_tensor(n).long()
        return self.sigmas.to(device=n.device, dtype=dtype)[n]

    def __repr__(self) -> str:
        return (
            f"EDMSchedule(num_steps={self.num_steps}, sigma_min={self.sigma_min:.4g}, "
            f"sigma_max={self.sigma_max:.4g}, sigma_data={self.sigma_data})"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (exact: floats round-trip); :meth:`from_dict` reads them back.

        >>> s = EDMSchedule.exponential(10)
        >>> torch.equal(EDMSchedule.from_dict(s.to_dict()).sigmas, s.sigmas)
        True
        """
        return {
            "type": "EDMSchedule",
            "sigmas": self.sigmas[1:].tolist(),
            "sigma_data": self.sigma_data,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EDMSchedule:
        """The schedule of :meth:`to_dict` settings (checked as the constructor checks)."""
        _check_dict(data, "EDMSchedule", ("sigmas", "sigma_data"))
        return cls(data["sigmas"], data["sigma_data"])


def _check_dict(data: Any, name: str, keys: tuple[str, ...]) -> None:
    # to_dict's exact keys: a misspelt or missing setting is an error, never a silent default
    want = {"type", *keys}
    if not isinstance(data, Mapping) or set(data) != want or data["type"] != name:
        got = sorted(data) if isinstance(data, Mapping) else type(data).__name__
        raise InvalidValue("schedule", f"{name} settings with keys {sorted(want)}", repr(got))


__all__ = [
    "BETA_SCHEDULES",
    "PREDICTION_TYPES",
    "DiscreteSchedule",
    "EDMSchedule",
    "Schedule",
    "lcm_boundary_scalings",
    "linear_betas",
    "make_betas",
    "scaled_linear_betas",
    "squaredcos_cap_v2_betas",
]
