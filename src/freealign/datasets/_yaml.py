"""A safe YAML loader for the OPV2V / V2XSet metadata files as their tools wrote them.

On top of ``yaml.SafeLoader`` (never ``yaml.Loader``: these files come from elsewhere):

- floats without a dot such as ``1e-05`` are floats, as OpenCOOD's ``load_yaml`` reads them
  (YAML 1.1 would read a string);
- ``!!python/tuple`` becomes a list;
- numpy scalars that ``yaml.dump`` wrote as
  ``!!python/object/apply:numpy.core.multiarray.scalar [!!python/object/apply:numpy.dtype ...,
  !!binary ...]`` (or ``numpy._core``) become Python numbers: the dtype must be a plain numeric
  one (bool, integer, float) and the bytes are decoded with ``numpy.frombuffer``; nothing is
  imported or called by name.

Every other ``!!python/...`` tag (pickled numpy arrays, arbitrary objects) is refused with a
``yaml.YAMLError`` naming the tag and the line.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["load_yaml"]

_Base: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _OpenCOODSafeLoader(_Base):  # type: ignore[misc, valid-type]
    """SafeLoader plus the three additions of the module docstring."""


_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.VERBOSE,
)
_OpenCOODSafeLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT,
                                          list("-+0123456789."))

_PY = "tag:yaml.org,2002:python/"
_SCALAR_TAGS = ("object/apply:numpy.core.multiarray.scalar",
                "object/apply:numpy._core.multiarray.scalar")
_DTYPE_TAG = "object/apply:numpy.dtype"


def _error(node: yaml.Node, message: str) -> yaml.constructor.ConstructorError:
    return yaml.constructor.ConstructorError(None, None, message, node.start_mark)


def _apply_args(loader: Any, node: yaml.Node) -> tuple[list[Any], dict[str, Any]]:
    """The ``args`` and the rest of a ``!!python/object/apply`` node (sequence or mapping)."""
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True), {}
    if isinstance(node, yaml.MappingNode):
        fields = loader.construct_mapping(node, deep=True)
        return list(fields.get("args", [])), fields
    raise _error(node, f"expected a sequence or a mapping under {node.tag}")


def _numpy_dtype(loader: Any, node: yaml.Node) -> np.dtype:
    args, fields = _apply_args(loader, node)
    code = args[0] if args else None
    if not isinstance(code, str):
        raise _error(node, f"numpy.dtype: expected a type code such as 'f8', got {code!r}")
    try:
        dtype = np.dtype(code)
    except TypeError:
        raise _error(node, f"numpy.dtype: unknown type code {code!r}") from None
    if dtype.kind not in "biuf":
        raise _error(node, f"numpy.dtype: only numeric scalars are read, got {code!r}")
    state = fields.get("state")
    if isinstance(state, (list, tuple)) and len(state) > 1 and state[1] in ("<", ">"):
        dtype = dtype.newbyteorder(state[1])
    return dtype


def _numpy_scalar(loader: Any, node: yaml.Node) -> float | int | bool:
    args, _ = _apply_args(loader, node)
    if len(args) != 2 or not isinstance(args[0], np.dtype) or not isinstance(args[1], bytes):
        raise _error(node, "numpy scalar: expected [numpy.dtype, !!binary bytes]")
    dtype, data = args
    if len(data) != dtype.itemsize:
        raise _error(node, f"numpy scalar: {len(data)} bytes for a {dtype.itemsize}-byte {dtype}")
    return np.frombuffer(data, dtype=dtype)[0].item()


def _python_tag(loader: Any, suffix: str, node: yaml.Node) -> Any:
    if suffix == "tuple":
        return loader.construct_sequence(node, deep=True)
    if suffix == _DTYPE_TAG:
        return _numpy_dtype(loader, node)
    if suffix in _SCALAR_TAGS:
        return _numpy_scalar(loader, node)
    raise _error(node, f"refusing the Python-specific tag !!python/{suffix} (only tuples and "
                       "numpy number scalars are read; re-save the file with plain lists)")


_OpenCOODSafeLoader.add_multi_constructor(_PY, _python_tag)


def load_yaml(path: Path, where: str) -> Any:
    """Parse one YAML file with the loader above.

    Raises:
        ValueError: the file is missing, not valid YAML or holds a refused tag; the message
            starts with ``where`` and the line number when the parser knows it.
    """
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{where}: file not found") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{where}: not a UTF-8 text file ({exc.reason})") from exc
    try:
        return yaml.load(text, Loader=_OpenCOODSafeLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ValueError(f"{where}{line}: not readable YAML ({problem})") from exc
