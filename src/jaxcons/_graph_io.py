"""Reading graphs from edge-list files: CSV `src,dst[,weight]` and JSON.

The readers are strict: every message names the file and the line or edge, and anything that
could be read two ways is refused instead of guessed (a header that is not one of the documented
ones, a weight given twice, a duplicated JSON key, Python-only number forms such as `1_0`). A UTF-8
byte-order mark is read and dropped. Valid files of millions of edges are parsed by NumPy in one
pass; the line-by-line reader runs only to name what is wrong.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import stat
from typing import NamedTuple

import numpy as np

from ._errors import GraphError
from ._limits import check_edge_count
from ._validate import parse_number

#: Column names a CSV header may use, in any order (`source`/`target` as pandas and networkx
#: write them); a header must name the source and the destination, and may name the weight.
CSV_HEADER_NAMES = {
    "src": "src",
    "source": "src",
    "dst": "dst",
    "target": "dst",
    "weight": "weight",
}
#: Keys of a JSON graph object.
JSON_KEYS = ("edges", "n", "weights")
#: Keys of one JSON edge given as an object.
JSON_EDGE_KEYS = ("src", "dst", "weight")
_MAX_EXACT_ID = 2**53


class EdgeFile(NamedTuple):
    """What an edge-list file holds: `n` nodes, `pairs` `(E, 2)` `(src, dst)` ids in `[0, n)`,
    `weights` `(E,)` or `None`, `labels` the original ids when renumbered (else `None`), and the
    `path` for messages. `Graph.from_file` builds the `Graph` (this module sits below it)."""

    n: int
    pairs: np.ndarray
    weights: np.ndarray | None
    labels: np.ndarray | None
    path: str


def read_edge_file(path: str | os.PathLike) -> EdgeFile:
    """Read the CSV or JSON edge list at `path` (see `Graph.from_file` for the formats)."""
    path = os.fspath(path)
    try:
        if not stat.S_ISREG(os.stat(path).st_mode) and not os.path.isdir(path):
            raise GraphError(
                f"graph file {path!r} is not a regular file (a device or pipe is not read)"
            )
        with open(path, encoding="utf-8-sig") as fh:  # -sig: a byte-order mark is dropped
            text = fh.read()
    except OSError as exc:
        raise GraphError(f"cannot read graph file {path!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise GraphError(
            f"graph file {path!r} is not UTF-8 text (expected a CSV or JSON edge list)"
        ) from None
    if path.lower().endswith(".json") or text.lstrip()[:1] in ("[", "{"):
        return _graph_from_json(path, text)
    return _graph_from_csv(path, text)


def _build(path: str, pairs, weights, n: int | None) -> EdgeFile:
    pairs = np.asarray(pairs)
    if pairs.size == 0:
        raise GraphError(f"{path}: no edges found")
    check_edge_count(path, len(pairs), "the edge count")
    labels = None
    if n is None:
        pairs, n, labels = _renumber(path, pairs)
    return EdgeFile(n, pairs, weights, labels, path)


def _renumber(path: str, pairs: np.ndarray):
    """Map the node ids of a file to `0..n-1` in sorted order when they are not already so.

    A file names its nodes by the ids in its edges (and `n` only where a JSON file gives it). When
    those ids are exactly `0..n-1` they are kept; otherwise (e.g. ids `5, 7, 9`, or `0, 1, 3`)
    node `k` is the `k`-th smallest id, `Graph.node_labels` holds the original ids and the
    graph's `renumbered` note says so. Negative ids are refused.
    """
    low, high = pairs.min(), pairs.max()
    if low < 0:
        raise GraphError(f"{path}: node ids must be >= 0, got {int(low)}")
    if pairs.dtype != object and high < 4 * pairs.size:  # ids by counting: O(E + max id)
        ids = np.flatnonzero(np.bincount(pairs.ravel(), minlength=int(high) + 1))
    else:
        ids = np.unique(pairs)
    if ids[-1] == ids.size - 1:
        return pairs, int(ids.size), None
    return np.searchsorted(ids, pairs), int(ids.size), tuple(ids.tolist())


def _node_id(cell: str):
    """An integer node id, or None (integral numbers such as `3.0` count as integers)."""
    try:
        x = parse_number(cell)
    except ValueError:
        return None
    if isinstance(x, int):
        return x
    return int(x) if math.isfinite(x) and x.is_integer() and abs(x) <= _MAX_EXACT_ID else None


# ------------------------------------------------------------------------------------------ CSV
def _header(path: str, lineno: int, cells: list[str], raw: str) -> list[str]:
    """The column roles of a header line, or `GraphError`: a first line that is not an edge
    must be a documented header."""
    roles = [CSV_HEADER_NAMES.get(c.lower()) for c in cells]
    if None in roles or len(set(roles)) != len(roles) or not {"src", "dst"} <= set(roles):
        raise GraphError(
            f"{path}, line {lineno}: {raw!r} is neither an edge (two integer node ids and an "
            "optional weight) nor a header (the column names src, dst and optionally weight, "
            "in any order; source/target are accepted for src/dst)"
        )
    return roles


def _graph_from_csv(path: str, text: str) -> EdgeFile:
    lines = text.splitlines()
    roles = None
    start = 0  # index of the first data line
    for k, raw in enumerate(lines):
        cells = _cells(raw)
        if all(not c for c in cells) or cells[0].startswith("#"):
            continue
        if any(_is_number(c) for c in cells) and all(_is_number(c) or not c for c in cells):
            start = k
            break
        roles = _header(path, k + 1, cells, raw)
        start = k + 1
        break
    else:
        raise GraphError(f"{path}: no edges found")
    fast = _csv_fast(lines, start, roles)
    if fast is not None:
        pairs, weights = fast
    else:
        pairs, weights = _csv_slow(path, lines, start, roles)
    return _build(path, pairs, weights, None)


def _cells(raw: str) -> list[str]:
    """The comma-separated cells of a line, stripped, a cell's surrounding double quotes removed
    (`"0","1"`, as some spreadsheets write numbers)."""
    cells = [c.strip() for c in raw.split(",")]
    return [c[1:-1].strip() if len(c) >= 2 and c[0] == c[-1] == '"' else c for c in cells]


_CSV_FAST_CHARS = re.compile(r"[^0-9eE+\-., \t\r\n]")


def _csv_fast(lines: list[str], start: int, roles):
    """`(pairs, weights)` parsed by NumPy, or None to fall back to the line-by-line reader
    (which either names the problem or reads what NumPy could not, e.g. mixed 2/3 columns)."""
    body = "\n".join(lines[start:])
    body = re.sub(r"(?m)^[ \t]*#.*$", "", body)
    if _CSV_FAST_CHARS.search(body):
        return None
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "empty input" and the like: let the slow path say
            arr = np.loadtxt(io.StringIO(body), delimiter=",", dtype=np.float64, ndmin=2)
    except (ValueError, UserWarning):
        return None
    width = len(roles) if roles is not None else arr.shape[1]
    if arr.shape[0] == 0 or arr.shape[1] != width or width not in (2, 3):
        return None
    roles = roles or ["src", "dst", "weight"][:width]
    src, dst = arr[:, roles.index("src")], arr[:, roles.index("dst")]
    ids = np.stack([src, dst], axis=1)
    if not (np.all(ids == np.round(ids)) and np.all(np.abs(ids) <= _MAX_EXACT_ID)):
        return None
    w = arr[:, roles.index("weight")] if "weight" in roles else np.ones(arr.shape[0])
    if not np.all(np.isfinite(w) & (w > 0)):
        return None
    return ids.astype(np.int64), w


def _csv_slow(path: str, lines: list[str], start: int, roles):
    pairs, weights = [], []
    for k in range(start, len(lines)):
        raw, lineno = lines[k], k + 1
        cells = _cells(raw)
        if all(not c for c in cells) or cells[0].startswith("#"):
            continue
        if roles is not None:
            if len(cells) != len(roles):
                raise GraphError(
                    f"{path}, line {lineno}: expected {len(roles)} values (header "
                    f"{','.join(roles)}), got {raw!r}"
                )
            row = dict(zip(roles, cells, strict=True))
        elif len(cells) in (2, 3):
            row = dict(zip(["src", "dst", "weight"], cells, strict=False))
        else:
            raise GraphError(
                f"{path}, line {lineno}: expected 'src,dst' or 'src,dst,weight', got {raw!r}"
            )
        j, i = _node_id(row["src"]), _node_id(row["dst"])
        if j is None or i is None:
            bad = row["src"] if j is None else row["dst"]
            raise GraphError(
                f"{path}, line {lineno}: node ids must be integers, got {bad!r} in {raw!r}"
            )
        if "weight" in row:
            try:
                w = float(parse_number(row["weight"]))
            except ValueError:
                raise GraphError(
                    f"{path}, line {lineno}: the weight must be a number, got {row['weight']!r} "
                    f"in {raw!r}"
                ) from None
        else:
            w = 1.0
        if not np.isfinite(w) or w <= 0:
            raise GraphError(f"{path}, line {lineno}: weight must be finite and > 0, got {w}")
        pairs.append((j, i))
        weights.append(w)
    if not pairs:
        raise GraphError(f"{path}: no edges found")
    return np.asarray(pairs, dtype=object if _too_big(pairs) else np.int64), weights


def _too_big(pairs) -> bool:
    return any(abs(v) >= 2**63 for e in pairs for v in e)


def _is_number(s: str) -> bool:
    try:
        parse_number(s)
        return True
    except ValueError:
        return False


# ----------------------------------------------------------------------------------------- JSON
class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs):
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise _DuplicateKey(dup)
    return dict(pairs)


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _graph_from_json(path: str, text: str) -> EdgeFile:
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise GraphError(f"{path}, line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except _DuplicateKey as exc:
        raise GraphError(
            f"{path}: the key {exc.args[0]!r} appears twice in one JSON object; give it once"
        ) from None
    n = None
    weights = None
    if isinstance(doc, dict):
        unknown = [k for k in doc if k not in JSON_KEYS]
        if unknown:
            raise GraphError(
                f"{path}: unknown key {unknown[0]!r} in the graph object (expected 'edges' and "
                "optionally 'n', 'weights')"
            )
        if "edges" not in doc:
            raise GraphError(f"{path}: a JSON object must have the key 'edges'")
        n = doc.get("n")
        weights = doc.get("weights")
        doc = doc["edges"]
    if not isinstance(doc, list):
        raise GraphError(f"{path}: 'edges' must be a list of [src, dst] or [src, dst, weight]")
    if not doc:
        raise GraphError(f"{path}: no edges found")
    fast = _json_fast(doc, text)
    pairs, ws, has = fast if fast is not None else _json_slow(path, doc)
    if weights is not None:
        if has.any():
            raise GraphError(
                f"{path}: weights given twice: the key 'weights' and a weight on edge "
                f"{int(np.argmax(has))}; give one of them"
            )
        if not isinstance(weights, list):
            raise GraphError(f"{path}: 'weights' must be a list of numbers, one per edge")
        bad = [k for k, w in enumerate(weights) if not _number(w)]
        if bad:
            raise GraphError(
                f"{path}: 'weights' index {bad[0]} must be a number, got {weights[bad[0]]!r}"
            )
    elif has.any():
        weights = ws  # an edge without a weight has weight 1, as in a CSV file
    if isinstance(n, float) and n.is_integer() and abs(n) <= _MAX_EXACT_ID:
        n = int(n)  # `4.0`, as node ids may be written (both readers take them)
    if n is not None and (isinstance(n, bool) or not isinstance(n, int)):
        raise GraphError(f"{path}: 'n' must be an integer >= 2, got {n!r}")
    return _build(path, pairs, weights, n)


def _json_fast(doc: list, text: str):
    """`(pairs, weights or None, has_weight)` from a list of numeric `[src, dst(, weight)]`
    rows, by NumPy; None to fall back to the edge-by-edge reader (booleans, objects, strings,
    ragged rows...)."""
    if "true" in text or "false" in text or "null" in text:  # booleans: the exact reader
        return None
    try:
        arr = np.asarray(doc)
    except (TypeError, ValueError):
        return None
    if arr.dtype.kind not in "iuf" or arr.ndim != 2 or arr.shape[1] not in (2, 3):
        return None
    ids = arr[:, :2]
    if not (np.all(ids == np.round(ids)) and np.all(np.abs(ids) <= _MAX_EXACT_ID)):
        return None
    ws = arr[:, 2].astype(np.float64) if arr.shape[1] == 3 else None
    return ids.astype(np.int64), ws, np.full(arr.shape[0], arr.shape[1] == 3)


def _json_slow(path: str, doc: list):
    pairs, ws, has = [], [], []
    for k, e in enumerate(doc):
        if isinstance(e, dict):
            unknown = [key for key in e if key not in JSON_EDGE_KEYS]
            if unknown or "src" not in e or "dst" not in e:
                raise GraphError(
                    f"{path}: edge {k} must have the keys 'src', 'dst' and optionally 'weight', "
                    f"got {e!r}"
                )
            e = [e["src"], e["dst"]] + ([e["weight"]] if "weight" in e else [])
        if not isinstance(e, list) or len(e) not in (2, 3):
            raise GraphError(
                f"{path}: edge {k} must be [src, dst] or [src, dst, weight], got {e!r}"
            )
        if not all(_number(v) for v in e):
            raise GraphError(f"{path}: edge {k} must hold numbers, got {e!r}")
        for v in e[:2]:
            if not (math.isfinite(v) and float(v).is_integer()):
                raise GraphError(f"{path}: edge {k} = {e[:2]!r}: node ids must be integers")
        pairs.append((int(e[0]), int(e[1])))
        ws.append(float(e[2]) if len(e) == 3 else 1.0)
        has.append(len(e) == 3)
    big = _too_big(pairs)
    return (
        np.asarray(pairs, dtype=object if big else np.int64),
        np.asarray(ws, dtype=np.float64),
        np.asarray(has, dtype=bool),
    )
