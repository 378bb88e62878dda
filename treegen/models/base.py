"""Base class of tree generators, and their model files.

A generator is a :class:`torch.nn.Module` that follows the scikit-learn
estimator contract: hyper-parameters are the keyword arguments of
``__init__`` (stored under the same names), ``fit(X)`` learns and returns
``self``, learned state lives in registered buffers whose names end in
``_`` (so ``.to(device)`` / ``.to(dtype)`` move it), and ``sample(n,
generator=None)`` returns a :class:`~treegen.structures.TreeBatch`.

Adding a generator
------------------
Subclass :class:`TreeGenerator`; the subclass registers itself under its
class name (:func:`generator_class` finds it, so ``TreeGenerator.load``
can open its files)::

    class MyGenerator(TreeGenerator):
        _buffer_names = ("mean_", "parent_")      # learned state, saved and loaded

        def __init__(self, width=3):              # hyper-parameters only
            super().__init__()
            self.width = width
            self._declare_buffers()               # registers each name as a None buffer

        def fit(self, X):
            trees = self._as_batch(X)             # TreeBatch or Dataset of TreeBatch items
            self.mean_ = ...                      # assign tensors to the declared buffers
            return self

        def sample(self, n, generator=None):
            self._check_fitted()
            ...

        @classmethod
        def _check_state(cls, arrays, params):    # optional: shapes/values of a file's buffers
            ...                                   # raise ValueError("what is wrong")

Model files
-----------
``save(path)`` writes an ``.npz`` atomically with the keys ``format =
"treegen-model"``, ``version`` (:data:`VERSION`), ``class`` (the class name),
``params`` (the hyper-parameters as a JSON string) and one array per
buffer. ``load(path)`` reads it with ``allow_pickle=False`` and rejects a
file of another format, class or version, with missing or extra keys,
with pickled content, or with buffers of the wrong dtype or shape; every
message names the file and the problem.
"""

from __future__ import annotations

import inspect
import json
import zipfile
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_write
from ..io.trees import format_problem, read_arrays
from ..stats.features import as_tree_batch
from ..structures import TreeBatch

__all__ = [
    "FORMAT",
    "VERSION",
    "ModelFileError",
    "NotFittedError",
    "TreeGenerator",
    "generator_class",
    "generator_classes",
]

FORMAT = "treegen-model"
VERSION = 4  # 2: learned hyper-parameters (PCAGaussian.lambda_p_) are buffers; 3: branch presence; 4: the template
_READS = (1, 2, 3, 4)  # older files are read too
_META_KEYS = ("format", "version", "class", "params")
_REGISTRY: dict[str, type] = {}


class ModelFileError(ValueError):
    """A model file is missing keys, malformed, of another format or class, or holds pickled content."""


class NotFittedError(ValueError, AttributeError):
    """A generator was used before ``fit``."""


def generator_class(name: str) -> type:
    """The registered :class:`TreeGenerator` subclass called ``name``."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown generator class {name!r}; known: {sorted(_REGISTRY)}") from None


def generator_classes() -> dict[str, type]:
    """All registered generator classes by name."""
    return dict(_REGISTRY)


def _json_scalar(value):
    """NumPy / torch scalars in hyper-parameters as plain numbers."""
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:
        return value.item()
    raise TypeError(f"hyper-parameter value {value!r} ({type(value).__name__}) cannot be saved: use a number, string, bool or None")


class TreeGenerator(torch.nn.Module):
    """Interface of tree generators (see the module docstring for how to add one).

    Subclasses set ``_buffer_names`` (learned state, each ending in ``_``) and
    implement :meth:`fit` and :meth:`sample`.
    """

    _buffer_names: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _REGISTRY[cls.__name__] = cls

    # ------------------------------------------------------------- interface
    def fit(self, X) -> TreeGenerator:
        """Learn from ``X``: a ``TreeBatch`` or a Dataset of ``TreeBatch`` items. Returns ``self``."""
        raise NotImplementedError(f"{type(self).__name__} must implement fit(X)")

    def sample(self, n: int, generator: torch.Generator | None = None, **kw) -> TreeBatch:
        """``n`` new trees (a ``TreeBatch``); ``generator`` makes the draw reproducible."""
        raise NotImplementedError(f"{type(self).__name__} must implement sample(n, generator=None)")

    def forward(self, n: int, generator: torch.Generator | None = None, **kw) -> TreeBatch:
        """Same as :meth:`sample`."""
        return self.sample(n, generator=generator, **kw)

    # --------------------------------------------------------------- helpers
    def _declare_buffers(self) -> None:
        for name in self._buffer_names:
            self.register_buffer(name, None)

    @staticmethod
    def _as_batch(X) -> TreeBatch:
        """``X`` as one ``TreeBatch`` (a Dataset or iterable of ``TreeBatch`` items is concatenated)."""
        return as_tree_batch(X, "X")

    @property
    def is_fitted(self) -> bool:
        return all(getattr(self, name, None) is not None for name in self._buffer_names)

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            # a property that raised AttributeError (NotFittedError is one) lands here, and
            # nn.Module would replace its message with "no attribute": raise the property's own
            attr = getattr(type(self), name, None)
            if isinstance(attr, property):
                return attr.fget(self)
            raise

    def __sklearn_is_fitted__(self) -> bool:
        # learned state lives in buffers, which scikit-learn's check_is_fitted does not see
        return self.is_fitted

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # Unfitted buffers are None and left out of state_dict(), so torch would call a fitted
        # model's keys unexpected: give each incoming learned buffer a slot of its shape first
        # (a fitted model keeps its own dtype and device, as any module does). A whole learned
        # state is checked as a model file is, before anything is overwritten.
        incoming = {n: state_dict[prefix + n] for n in self._buffer_names if isinstance(state_dict.get(prefix + n), torch.Tensor)}
        if incoming:  # a state of an older version: what it lacks, as this model's hyper-parameters say
            arrays = dict(incoming)
            self._complete_state(arrays, self.get_params())
            for n in sorted(set(arrays) - set(incoming)):
                state_dict[prefix + n] = incoming[n] = torch.as_tensor(arrays[n])
        if 0 < len(incoming) < len(self._buffer_names):  # a learned state is whole or absent
            missing = [prefix + n for n in self._buffer_names if n not in incoming]
            error_msgs.append(f"{type(self).__name__} state: only part of a learned state, missing {missing}")
            return
        if incoming:
            try:
                self._check_state({n: v.detach().cpu().numpy() for n, v in incoming.items()}, self.get_params())
            except ValueError as exc:
                error_msgs.append(f"{type(self).__name__} state: {exc}")
                return
        for name, value in incoming.items():
            current = self._buffers.get(name)
            if current is None:
                self._buffers[name] = torch.empty_like(value)
            elif current.shape != value.shape:
                self._buffers[name] = current.new_empty(value.shape)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    def _check_fitted(self) -> None:
        """Raise :class:`NotFittedError` unless every buffer has been learned."""
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet: call fit(X) first")

    def get_params(self, deep: bool = True) -> dict:
        """Hyper-parameters: the ``__init__`` keyword arguments and their current values.

        ``deep`` is accepted for scikit-learn's ``clone``; there are no nested estimators.
        """
        sig = inspect.signature(type(self).__init__)
        return {
            name: getattr(self, name)
            for name, p in sig.parameters.items()
            if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        }

    def set_params(self, **params) -> TreeGenerator:
        """Change hyper-parameters (checked as ``__init__`` checks them); learned state is kept. Returns ``self``."""
        current = self.get_params()
        unknown = sorted(set(params) - set(current))
        if unknown:
            raise ValueError(f"unknown hyper-parameter(s) {unknown} for {type(self).__name__}; valid: {sorted(current)}")
        type(self)(**{**current, **params})  # the constructor's checks, on a throwaway instance
        for name, value in params.items():
            setattr(self, name, value)
        return self

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())

    # --------------------------------------------------------------- files
    def save(self, path) -> Path:
        """Write the model to ``path`` (``.npz``, no pickle) atomically; returns the path."""
        self._check_fitted()
        path = Path(path)
        arrays = {
            "format": np.array(FORMAT),
            "version": np.array(VERSION, dtype=np.int64),
            "class": np.array(type(self).__name__),
            "params": np.array(json.dumps(self.get_params(), default=_json_scalar)),
        }
        for name in self._buffer_names:
            arrays[name] = getattr(self, name).detach().cpu().numpy()
        with atomic_write(path) as f:
            np.savez(f, **arrays)
        return path

    @classmethod
    def load(cls, path, device=None) -> TreeGenerator:
        """Read a model written by :meth:`save`.

        Called on :class:`TreeGenerator` it opens any registered class; called
        on a subclass it requires the file to hold that class. Raises
        :class:`ModelFileError` (a ``ValueError``) naming the file and the problem.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such model file")
        try:
            archive = np.load(path, allow_pickle=False)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise ModelFileError(f"{path}: not a treegen .npz model file (not a NumPy .npz archive)") from exc
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise ModelFileError(f"{path}: not a treegen .npz model file (a single .npy array)")
        with archive:
            keys = set(archive.files)
            if "format" not in keys:
                raise ModelFileError(f"{path}: not a treegen model file (no 'format' key; has {sorted(keys)})")
            data = read_arrays(archive, path, ModelFileError)
        problem = format_problem(data["format"], FORMAT)
        if problem is not None:
            raise ModelFileError(f"{path}: {problem}")
        for key in _META_KEYS:
            if key not in data:
                raise ModelFileError(f"{path}: missing key {key!r} (has {sorted(data)})")
        version = data["version"]
        if version.dtype.kind not in "iu" or version.shape != ():
            raise ModelFileError(f"{path}: version must be an integer scalar, got {version!r}")
        if int(version) not in _READS:
            raise ModelFileError(f"{path}: unknown version {int(version)} (this treegen reads versions {list(_READS)})")
        name = data["class"]
        if name.dtype.kind != "U" or name.shape != ():
            raise ModelFileError(f"{path}: class must be a string, got {name!r}")
        name = str(name)
        if name not in _REGISTRY:
            raise ModelFileError(f"{path}: unknown generator class {name!r} (known: {sorted(_REGISTRY)})")
        klass = _REGISTRY[name]
        if cls is not TreeGenerator and not issubclass(klass, cls):
            raise ModelFileError(f"{path}: holds a {name} model, not a {cls.__name__}")
        params = data["params"]
        try:
            if params.dtype.kind != "U" or params.shape != ():
                raise ValueError("not a string")
            params = json.loads(str(params))
            if not isinstance(params, dict):
                raise ValueError("not a JSON object")
        except ValueError as exc:
            raise ModelFileError(f"{path}: params must be a JSON object of hyper-parameters ({exc})") from exc
        expected = set(_META_KEYS) | set(klass._buffer_names)
        if int(version) < VERSION:
            klass._complete_state(data, params)
        missing = sorted(set(klass._buffer_names) - set(data))
        if missing:
            raise ModelFileError(f"{path}: missing key(s) {missing} of a {name} model")
        extra = sorted(set(data) - expected)
        if extra:
            raise ModelFileError(f"{path}: unexpected key(s) {extra} in a {name} model")
        arrays = {k: data[k] for k in klass._buffer_names}
        try:
            model = klass(**params)
        except (TypeError, ValueError) as exc:
            raise ModelFileError(f"{path}: bad hyper-parameters {params} ({exc})") from exc
        try:
            klass._check_state(arrays, params)
        except ValueError as exc:
            raise ModelFileError(f"{path}: {exc}") from exc
        for k, a in arrays.items():
            setattr(model, k, torch.from_numpy(np.array(a, order="C", copy=True)).to(device))
        return model

    @classmethod
    def _complete_state(cls, arrays: dict, params: dict) -> None:
        """Add, in place, learned buffers that files and state dicts of older versions lack (default: none)."""

    @classmethod
    def _check_state(cls, arrays: dict[str, np.ndarray], params: dict) -> None:
        """Check the buffers of a model file; raise ``ValueError`` saying what is wrong."""
