"""The one loader for torch/pickle files (weights, checkpoints): it never runs pickled code.

``torch.load(weights_only=True)`` first. Only if that refuses a global (e.g. a Lightning
callback class in an old authors' checkpoint), a restricted unpickler: tensors, plain
containers, numbers, strings, dtypes, dgcloc's config dataclasses, and Lightning/argparse
objects turned into plain dicts. Any other global is refused with one line (docs/trust.md).
"""

from __future__ import annotations

import _compat_pickle
import codecs
import importlib
import pickle
import types
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch

from ..errors import DgclocError


class _Record(dict):
    """Stand-in for a pickled Lightning/argparse object: its state as a plain dict."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__()
        self.update(kwargs)

    def __setstate__(self, state: Any) -> None:
        parts = state if isinstance(state, tuple) else (state,)
        for part in parts:
            if isinstance(part, dict):
                self.update(part)


_ALLOWED = {
    ("collections", "OrderedDict"): OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("torch", "Size"): torch.Size,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("_codecs", "encode"): codecs.encode,  # how protocol 2 writes bytes
    ("argparse", "Namespace"): _Record,
}
# Imported on first use: dgcloc's own modules import this one.
_DATACLASSES = {
    ("dgcloc.model.config", "DGCGNNConfig"),
    ("dgcloc.training.config", "TrainConfig"),
    ("dgcloc.training.trainer", "TrainConfig"),  # its home in checkpoints before 2026-12-22
}
_STUBBED_PACKAGES = ("pytorch_lightning", "lightning", "lightning_fabric")


class _RefusedGlobal(pickle.UnpicklingError):
    """The file names a Python global outside the allow-list."""

    def __init__(self, module: str, name: str) -> None:
        super().__init__(f"{module}.{name}")
        self.qualname = f"{module}.{name}"


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        # Protocol 2 (torch.save's) writes Python 2 names, e.g. ``__builtin__.set``.
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if (module, name) in _DATACLASSES:
            return getattr(importlib.import_module(module), name)
        if module.split(".")[0] in _STUBBED_PACKAGES:
            return _Record
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        raise _RefusedGlobal(module, name)


def _restricted_load(file: Any, **kwargs: Any) -> Any:
    return _RestrictedUnpickler(file, **kwargs).load()


# What torch.load calls as ``pickle_module``: it subclasses ``Unpickler`` and calls ``load``.
_RESTRICTED_PICKLE = types.SimpleNamespace(
    Unpickler=_RestrictedUnpickler, load=_restricted_load, __name__="dgcloc_restricted_pickle"
)


def first_line(exc: BaseException) -> str:
    """``Type: first line`` of an exception, short enough for a one-line error."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def load_torch_file(
    path: str | Path, what: str = "checkpoint", error: type[DgclocError] = DgclocError
) -> Any:
    """The content of a ``torch.save`` file on CPU, without running any code it pickled.

    ``what`` names the file kind in messages; every failure (missing, truncated, foreign or
    unsafe file) raises ``error(message, path)``, one line.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} not found", path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        pass  # a global outside torch's allow-list (e.g. an old Lightning class): try ours
    except Exception as exc:
        raise error(f"not a readable {what} ({first_line(exc)})", path) from None
    try:
        # weights_only=False only hands unpickling to ``_RestrictedUnpickler``, whose
        # find_class is the allow-list: any other global stops the load before it is called.
        return torch.load(
            path, map_location="cpu", weights_only=False, pickle_module=_RESTRICTED_PICKLE
        )
    except _RefusedGlobal as exc:
        raise error(f"refusing to load pickled global {exc.qualname} (this file could run "
                    "code); only tensors, containers, numbers and strings are allowed "
                    "(docs/trust.md)", path) from None
    except Exception as exc:
        raise error(f"not a readable {what} ({first_line(exc)})", path) from None
