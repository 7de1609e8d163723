"""What every ``torch.export`` trace here runs under: eval mode, no grad, quiet, traceable masks.

Example:
    >>> import torch
    >>> m = torch.nn.Dropout(0.5).train()
    >>> with traceable(m):
    ...     m.training
    False
    >>> m.training
    True
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Iterator

import torch
from torch import nn

from ..prune.scoring import preserved_modes

# Loggers of the exporters that print one line per skipped folding etc.
_NOISY_LOGGERS = ("onnxscript", "torch.onnx", "torch.export", "torch._export", "coremltools")


def _plain_mask_check(mask, is_causal=None, size=None) -> bool:
    # nn.Transformer* compare a mask given without an ``is_causal`` hint against a fresh causal
    # mask (a data-dependent branch torch.export cannot trace). Answering "not causal" keeps
    # the explicit mask, which gives the same numbers; a hint given by the caller is kept.
    return is_causal is True


@contextlib.contextmanager
def quiet() -> Iterator[io.StringIO]:
    """Swallow the exporters' progress prints and bars (stdout and stderr), warnings and INFO
    logs; yields what was printed.

    >>> with quiet() as out:
    ...     print("hidden")
    >>> out.getvalue()
    'hidden\\n'
    """
    buf = io.StringIO()
    levels = {name: logging.getLogger(name).level for name in _NOISY_LOGGERS}
    try:
        for name in _NOISY_LOGGERS:
            logging.getLogger(name).setLevel(logging.ERROR)
        with (
            warnings.catch_warnings(),
            contextlib.redirect_stdout(buf),
            contextlib.redirect_stderr(buf),
        ):
            warnings.simplefilter("ignore")
            yield buf
    finally:
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


@contextlib.contextmanager
def traceable(module: nn.Module) -> Iterator[None]:
    """Eval mode (restored after), ``no_grad`` and traceable causal-mask detection.

    >>> with traceable(torch.nn.Linear(2, 2)):
    ...     torch.is_grad_enabled()
    False
    """
    from torch.nn.modules import transformer

    original = getattr(transformer, "_detect_is_causal_mask", None)
    with preserved_modes(module), torch.no_grad():
        module.eval()
        if original is not None:
            transformer._detect_is_causal_mask = _plain_mask_check
        try:
            yield
        finally:
            if original is not None:
                transformer._detect_is_causal_mask = original


__all__ = ["quiet", "traceable"]
