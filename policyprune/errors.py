"""The library's validation errors and the one number checker every config and CLI flag uses.

Bad input raises :class:`InvalidValue` (a ``ValueError``) or :class:`InvalidType` (a
``TypeError``); an unusable saved file raises :class:`CorruptArtifact` (a ``ValueError``).
Existing ``except ValueError`` / ``except TypeError`` code keeps working. All three are
:class:`ValidationError` subclasses: the CLI maps those (and ``FileNotFoundError`` for a missing input
path) to one line on stderr and exit code 2. :class:`WriteFailed` (an ``OSError``: disk full,
read-only) means good input on a machine that refused the write. Any other exception is a bug
and shows as one (traceback, exit code 1).

Every message names the field, what was expected and what was received::

    lr: expected a finite float > 0, got nan

Example:
    >>> check_real("lr", 1e-4, low=0, low_open=True)
    0.0001
    >>> check_real("lr", float("nan"), low=0, low_open=True)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: lr: expected a finite float > 0, got nan
    >>> check_int("prune_steps", 2.5, low=1)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidType: prune_steps: expected an int >= 1, got float 2.5
    >>> isinstance(InvalidValue("x", "y", 1), ValueError)
    True
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Iterable
from typing import Any


def _shown(value: Any) -> str:
    return repr(value)


class ValidationError(Exception):
    """Mixin of the library's input errors: ``field``, ``expected`` and ``got`` are kept as
    attributes, so callers (and tests) can read them without parsing the message."""

    field: str
    expected: str
    got: Any

    def __init__(
        self,
        field: str,
        expected: str,
        got: Any,
        hint: str | None = None,
        *,
        message: str | None = None,
    ) -> None:
        self.field, self.expected, self.got = field, expected, got
        text = message or f"{field}: expected {expected}, got {got}"
        # the next class in the MRO: ValueError / TypeError of the concrete subclass
        super().__init__(text + (f"; {hint}" if hint else ""))


class InvalidValue(ValidationError, ValueError):
    """A value of the right type but outside what is accepted (range, choice, finiteness).

    >>> err = InvalidValue("tau", "a finite float > 0", "inf")
    >>> str(err), err.field, isinstance(err, ValueError)
    ('tau: expected a finite float > 0, got inf', 'tau', True)
    """


class InvalidType(ValidationError, TypeError):
    """A value of the wrong type (a string where a number belongs, a config in the wrong slot).

    >>> err = InvalidType("gate_lr_mult", "a finite float", "str '10'")
    >>> str(err), isinstance(err, TypeError)
    ("gate_lr_mult: expected a finite float, got str '10'", True)
    """


class CorruptArtifact(ValidationError, ValueError):
    """A saved file that cannot be used: truncated, of another format, edited by hand, or
    inconsistent with the files beside it. The message names the file, what is wrong and what
    to do; ``path``, ``problem`` and ``fix`` are kept as attributes.

    >>> err = CorruptArtifact("run/prune.json", "not valid JSON (line 1)", "save the model again")
    >>> str(err)
    'run/prune.json: not valid JSON (line 1); save the model again'
    >>> isinstance(err, ValueError)
    True
    """

    def __init__(self, path: str | os.PathLike, problem: str, fix: str) -> None:
        self.path, self.problem, self.fix = os.fspath(path), problem, fix
        self.field, self.expected, self.got = self.path, fix, problem
        ValueError.__init__(self, f"{self.path}: {problem}; {fix}")


class WriteFailed(OSError):
    """The operating system refused a write (disk full, read-only file system, no permission).

    Raised by the atomic writers only after the temp copy is removed, so the message can say
    that the target was not changed. It is an ``OSError`` with the original ``errno`` (not a
    validation error: the input was fine, the machine was not).

    >>> import errno
    >>> err = WriteFailed("out/m.onnx", OSError(errno.ENOSPC, "No space left on device"))
    >>> err.errno == errno.ENOSPC, str(err)
    (True, 'out/m.onnx: could not write (No space left on device); nothing was changed')
    """

    def __init__(self, path: str | os.PathLike, cause: OSError, unchanged: str | None = None):
        self.path = os.fspath(path)
        reason = cause.strerror or str(cause)
        text = f"{self.path}: could not write ({reason}); " + (unchanged or "nothing was changed")
        OSError.__init__(self, cause.errno, text)

    def __str__(self) -> str:
        return str(self.args[1])


def is_int(value: Any) -> bool:
    """True for Python / numpy integers, never for ``bool``.

    >>> is_int(3), is_int(True), is_int(3.0)
    (True, False, False)
    """
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """True for finite int / float values (not ``bool``, not NaN or infinity).

    >>> is_real(1), is_real(float("inf")), is_real("1")
    (True, False, False)
    """
    return (
        isinstance(value, numbers.Real)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def _bounds(kind: str, low, high, low_open: bool, high_open: bool) -> str:
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high}")
    if low is not None and high is not None:
        lo_b, hi_b = ("(" if low_open else "["), (")" if high_open else "]")
        return f"{kind} in {lo_b}{low}, {high}{hi_b}"
    return f"{kind} {' and '.join(parts)}".rstrip()


def _in_range(v: float, low, high, low_open: bool, high_open: bool) -> bool:
    if low is not None and (v <= low if low_open else v < low):
        return False
    if high is not None and (v >= high if high_open else v > high):
        return False
    return True


def check_real(
    field: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    optional: bool = False,
) -> float | None:
    """``value`` as a float when it is a finite real number inside the bounds; else a clear
    error. ``optional=True`` lets ``None`` through.

    >>> check_real("tau", 0.5, low=0, low_open=True)
    0.5
    >>> check_real("ema", 1.0, low=0, high=1, high_open=True)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: ema: expected a finite float in [0, 1), got 1.0
    """
    if value is None and optional:
        return None
    expected = _bounds("a finite float", low, high, low_open, high_open)
    if optional:
        expected = "None or " + expected
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise InvalidType(field, expected, f"{type(value).__name__} {_shown(value)}")
    v = float(value)
    if not math.isfinite(v) or not _in_range(v, low, high, low_open, high_open):
        raise InvalidValue(field, expected, _shown(v))
    return v


def check_int(
    field: str,
    value: Any,
    *,
    low: int | None = None,
    high: int | None = None,
    optional: bool = False,
) -> int | None:
    """``value`` as an int when it is an integer (not a bool, not a float) inside the bounds.

    >>> check_int("steps", 3, low=1)
    3
    >>> check_int("steps", 0, low=1)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: steps: expected an int >= 1, got 0
    """
    if value is None and optional:
        return None
    expected = _bounds("an int", low, high, False, False)
    if optional:
        expected = "None or " + expected
    if not is_int(value):
        raise InvalidType(field, expected, f"{type(value).__name__} {_shown(value)}")
    v = int(value)
    if not _in_range(v, low, high, False, False):
        raise InvalidValue(field, expected, _shown(v))
    return v


def check_choice(field: str, value: Any, choices: Iterable[Any]) -> Any:
    """``value`` when it is one of ``choices``.

    >>> check_choice("loss", "l1", ("l2", "huber"))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: loss: expected one of ['l2', 'huber'], got 'l1'
    """
    options = list(choices)
    if not isinstance(value, (str, int, float, type(None))):
        raise InvalidType(field, f"one of {options}", f"{type(value).__name__} {_shown(value)}")
    if value not in options:
        raise InvalidValue(field, f"one of {options}", _shown(value))
    return value


def check_type(field: str, value: Any, kind: type | tuple[type, ...], expected: str) -> Any:
    """``value`` when it is an instance of ``kind``; else :class:`InvalidType`.

    >>> check_type("groups", "decoder", (list, tuple), "a list of group names")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidType: groups: expected a list of group names, got str 'decoder'
    """
    if not isinstance(value, kind):
        raise InvalidType(field, expected, f"{type(value).__name__} {_shown(value)}")
    return value


__all__ = [
    "CorruptArtifact",
    "InvalidType",
    "InvalidValue",
    "ValidationError",
    "WriteFailed",
    "check_choice",
    "check_int",
    "check_real",
    "check_type",
    "is_int",
    "is_real",
]
