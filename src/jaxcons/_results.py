"""One convention for the records that functions return.

Every public result is a frozen record (an `eqx.Module`, or for the simulation result a frozen
dataclass) with

- `to_dict()`: a JSON-ready document (plain `dict`/`list`/`str`/`int`/`float`/`bool`/`None`;
  arrays as nested lists; non-finite floats as Python floats, which `json.dumps` writes as
  `Infinity`/`NaN` unless a caller asks for strict JSON);
- `columns()`: the result's table as equal-length 1-D arrays (a per-step, per-tau, per-edge
  or per-regime table; one row of the scalar entries for a result without one);
- `to_dataframe()`: that table as a `pandas.DataFrame` (pandas is optional), with the rest of
  the document in `DataFrame.attrs`.

`AbstractResult` gives the defaults: `to_dict` from the fields, `columns` from the scalar
entries of `to_dict`, `to_dataframe` from `columns`.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import equinox as eqx
import numpy as np

__all__ = ["AbstractResult", "jsonable", "record_dict", "dataframe"]


def jsonable(value: Any) -> Any:
    """`value` as plain Python data: arrays (NumPy or JAX) as nested lists, NumPy scalars as
    Python numbers, tuples as lists, records with `to_dict` through it, other dataclasses
    field by field, enumerations by value."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "to_dict") and callable(value.to_dict):
        return value.to_dict()
    if isinstance(value, enum.Enum):
        return jsonable(value.value)
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "__array__") or isinstance(value, np.ndarray):
        arr = np.asarray(value)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return record_dict(value)
    return str(value)


def record_dict(obj: Any, *, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The fields of the dataclass (or `eqx.Module`) `obj`, as `jsonable` data, in field
    order, less those named in `skip`."""
    return {
        f.name: jsonable(getattr(obj, f.name))
        for f in dataclasses.fields(obj)
        if f.name not in skip
    }


def _scalar(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def dataframe(columns: dict[str, Any], attrs: dict[str, Any], owner: str):
    """A `pandas.DataFrame` of `columns` (equal-length 1-D), with `attrs` attached.

    **Raises:** `ImportError` naming `owner` when pandas is not installed (it is optional);
    `ValueError` when the columns have different lengths (a defect of `owner.columns()`)."""
    try:
        import pandas as pd
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            f"{owner}.to_dataframe() needs pandas, which jaxcons does not install: "
            "pip install pandas"
        ) from exc
    lengths = {name: len(col) for name, col in columns.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{owner}.columns() gave columns of different lengths: {lengths}")
    df = pd.DataFrame(dict(columns))
    df.attrs.update(attrs)
    return df


class AbstractResult(eqx.Module):
    """Base of the result records: `to_dict`, `columns`, `to_dataframe` (module docstring).

    Concrete results override `to_dict` where the document holds derived values (intervals,
    verdicts) and `columns` where they have a natural table."""

    def to_dict(self) -> dict[str, Any]:
        """The result as a JSON-ready document (the fields, arrays as lists). Non-finite
        numbers stay floats (`inf`, `nan`), which `json.dumps` writes as `Infinity` / `NaN`
        (not strict JSON; `allow_nan=False` refuses them); the command line's `--json` files
        write them as the strings `"inf"`, `"nan"`."""
        return record_dict(self)

    def columns(self) -> dict[str, np.ndarray | list]:
        """The result's table: equal-length 1-D columns (here: one row of the scalar entries
        of `to_dict()`)."""
        return {k: [v] for k, v in self.to_dict().items() if _scalar(v)}

    def to_dataframe(self):
        """`columns()` as a `pandas.DataFrame`; the entries of `to_dict()` that are not
        columns are in its `attrs`."""
        cols = self.columns()
        doc = self.to_dict()
        attrs = {k: v for k, v in doc.items() if k not in cols}
        return dataframe(cols, attrs, type(self).__name__)
