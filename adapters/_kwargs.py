"""Constructor arguments the bundled reference classes keep, so a saved model can be rebuilt.

:func:`records_init_kwargs` decorates a reference class: each instance built by that class
itself (not by a subclass, whose signature may differ) keeps the arguments it was called with,
defaults filled in. They survive ``copy.deepcopy``, pickling and pruning (pruning changes the
depth, which the adapters' ``model_spec`` overrides from the prune result). The adapters' own
``model_spec`` / ``build_model`` turn them into JSON and back.

Example:
    >>> from torch import nn
    >>> @records_init_kwargs
    ... class Net(nn.Module):
    ...     def __init__(self, width: int, depth: int = 2) -> None:
    ...         super().__init__()
    >>> init_kwargs(Net(8), Net)
    {'width': 8, 'depth': 2}
    >>> class Sub(Net):
    ...     pass
    >>> init_kwargs(Sub(8), Net) is None  # another class: its arguments may mean other things
    True
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, TypeVar

from torch import nn

from policyprune.errors import InvalidType, InvalidValue

_ATTR = "_policyprune_init_kwargs"
C = TypeVar("C", bound=type)


def records_init_kwargs(cls: C) -> C:
    """Make instances of ``cls`` keep their constructor arguments (see the module doc)."""
    init = cls.__init__
    signature = inspect.signature(init)

    @functools.wraps(init)
    def __init__(self: nn.Module, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        if type(self) is cls:
            bound = signature.bind(self, *args, **kwargs)
            bound.apply_defaults()
            arguments = dict(bound.arguments)
            arguments.pop(next(iter(signature.parameters)))  # self
            # A plain instance attribute (nn.Module keeps non-tensor values in __dict__).
            self.__dict__[_ATTR] = (cls.__qualname__, arguments)

    cls.__init__ = __init__  # type: ignore[misc]
    return cls


def init_kwargs(module: Any, cls: type) -> dict[str, Any] | None:
    """The arguments ``module`` was built with when it is an instance of exactly ``cls`` built
    by its (decorated) constructor; else ``None``."""
    if type(module) is not cls:
        return None
    saved = vars(module).get(_ATTR)
    if not (isinstance(saved, tuple) and saved[0] == cls.__qualname__):
        return None
    return dict(saved[1])


def with_depth(
    kwargs: dict[str, Any], depth: Any, names: dict[str, str], family: str
) -> dict[str, Any]:
    """``kwargs`` with the depth arguments set from ``depth`` (block group -> blocks);
    ``names`` maps each block group to its constructor argument.

    >>> with_depth({"n_layer": 8}, {"decoder": 4}, {"decoder": "n_layer"}, "dpt")
    {'n_layer': 4}
    """
    out = dict(kwargs)
    for group, blocks in dict(depth or {}).items():
        if group not in names:
            raise InvalidValue(
                f"depth of {family} block group", f"one of {sorted(names)}", repr(group)
            )
        out[names[group]] = int(blocks)
    return out


def json_ready(kwargs: dict[str, Any], where: str) -> dict[str, Any]:
    """``kwargs`` checked to be JSON values (None, bool, int, float, str, lists of those).

    >>> json_ready({"a": 1, "b": (2, 3)}, "spec")
    {'a': 1, 'b': [2, 3]}
    """

    def plain(key: str, value: Any) -> Any:
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, (list, tuple)):
            return [plain(key, v) for v in value]
        raise InvalidType(f"{where}[{key!r}]", "a JSON value", type(value).__name__)

    return {str(k): plain(k, v) for k, v in kwargs.items()}


def spec_kwargs(spec: Any, cls: type, where: str = "model spec") -> dict[str, Any]:
    """The ``kwargs`` of ``{"class": cls.__name__, "kwargs": {...}}``, checked.

    >>> spec_kwargs({"class": "int", "kwargs": {}}, int)
    {}
    >>> spec_kwargs({"class": "Linear", "kwargs": {}}, int)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: model spec: expected {'class': 'int', 'kwargs': {...}}, got class 'Linear'
    """
    expected = f"{{'class': {cls.__name__!r}, 'kwargs': {{...}}}}"
    if not isinstance(spec, dict) or set(spec) != {"class", "kwargs"}:
        got = sorted(spec) if isinstance(spec, dict) else type(spec).__name__
        raise InvalidValue(where, expected, f"keys {got}")
    if spec["class"] != cls.__name__:
        raise InvalidValue(where, expected, f"class {spec['class']!r}")
    if not isinstance(spec["kwargs"], dict):
        raise InvalidType(f"{where}['kwargs']", "a dict", type(spec["kwargs"]).__name__)
    return dict(spec["kwargs"])


def edm_wrapped_spec(
    policy: Any,
    wrapper: type,
    inner: type,
    depth: Any,
    names: dict[str, str],
    family: str,
    device: str | None,
) -> dict[str, Any] | None:
    """The spec of an EDM ``GCDenoiser(inner(**kwargs), sigma_data)`` (MDT-V, MoDE):
    ``{"class": "GCDenoiser", "sigma_data": sd, "inner": {"class": ..., "kwargs": ...}}``;
    ``None`` unless both are exactly the reference classes with recorded arguments. ``device``
    replaces the recorded one (a rebuilt model is placed by its caller)."""
    if type(policy) is not wrapper:
        return None
    kwargs = init_kwargs(policy.inner_model, inner)
    sigma_data = vars(policy).get("sigma_data")
    if kwargs is None or isinstance(sigma_data, bool) or not isinstance(sigma_data, (int, float)):
        return None
    kwargs = with_depth({**kwargs, "device": device}, depth, names, family)
    return {
        "class": wrapper.__name__,
        "sigma_data": float(sigma_data),
        "inner": {"class": inner.__name__, "kwargs": json_ready(kwargs, "model spec inner")},
    }


def build_edm_wrapped(spec: Any, wrapper: type, inner: type) -> nn.Module:
    """The model of an :func:`edm_wrapped_spec` description."""
    expected = f"{{'class': {wrapper.__name__!r}, 'sigma_data': float, 'inner': {{...}}}}"
    if not isinstance(spec, dict) or set(spec) != {"class", "sigma_data", "inner"}:
        got = sorted(spec) if isinstance(spec, dict) else type(spec).__name__
        raise InvalidValue("model spec", expected, f"keys {got}")
    if spec["class"] != wrapper.__name__:
        raise InvalidValue("model spec", expected, f"class {spec['class']!r}")
    kwargs = spec_kwargs(spec["inner"], inner, "model spec['inner']")
    return wrapper(inner(**kwargs), sigma_data=spec["sigma_data"])


__all__ = [
    "build_edm_wrapped",
    "edm_wrapped_spec",
    "init_kwargs", "json_ready", "records_init_kwargs", "spec_kwargs", "with_depth"]
