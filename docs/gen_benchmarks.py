"""MkDocs hook: pages whose numbers come from files, never typed by hand.

- `benchmarks.md`: the placeholder `<!-- benchmark-results -->` becomes one section per
  `benchmarks/results/*.json`, rendered generically (scalars as key/value tables, dicts of
  records and lists of records as tables), so a benchmark that adds or renames a key still
  renders.
- `api/*.md`: a placeholder `<!-- api: MODULE MODULE ... -->` becomes one `::: jaxcons.NAME`
  block (mkdocstrings) for every public name that `jaxcons/__init__.py` re-exports from those
  private modules; `<!-- api: * -->` takes every public name no other page claims. The API
  reference therefore covers every public name, and a new re-export appears without an edit.

- `guide/cli.md`: the placeholder `<!-- cli-help -->` becomes the `--help` text of every
  subcommand, from the parser itself (so the page always shows the real option names).
- Formulas (`\\( ... \\)`, `\\[ ... \\]`, marked by `pymdownx.arithmatex`) become MathML at build
  time (latex2mathml), which browsers render natively: the site needs no script and no network.
- Docstring examples (`>>>` lines and their output) render as code blocks: a Markdown
  preprocessor wraps them in a `pycon` fence (the docstrings are plain Markdown otherwise).

Run by `mkdocs build` (see `hooks:` in mkdocs.yml); no network. Only the command-line page
imports jaxcons (its argument parsers).
"""

from __future__ import annotations

import ast
import json
import math
import re
from pathlib import Path

from markdown import Extension
from markdown.preprocessors import Preprocessor
from mkdocs.plugins import event_priority

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
INIT = ROOT / "src" / "jaxcons" / "__init__.py"

_API = re.compile(r"<!--\s*api:(.*?)-->")
_BENCH = "<!-- benchmark-results -->"

# What each results file measures (the numbers themselves come from the file).
DESCRIPTIONS = {
    "mc_throughput": (
        "Plain Monte Carlo throughput of `jaxcons.simulate` in path-steps per second, with the "
        "NumPy and Numba baselines measured in the same run (`benchmarks/mc_throughput.py`)."
    ),
    "estimators": (
        "Plain against guided Monte Carlo: paths and wall time to a target relative standard "
        "error, and the coverage of the 95% intervals over many seeds "
        "(`benchmarks/estimators.py`)."
    ),
    "thresholds": (
        "Mean-square thresholds at scale: the i.i.d. generalized-eigenvalue method and the "
        "Markov root finder, against dense references where they fit "
        "(`benchmarks/thresholds.py`)."
    ),
    "lyapunov": (
        "The top Lyapunov exponent on `paper4` over a grid of tau and the almost-sure boundary "
        "`tau_as`, against a vectorised NumPy estimator of the same quantity "
        "(`benchmarks/lyapunov.py`)."
    ),
    "scale": (
        "Plain Monte Carlo against graph size (10^2 to 10^5 edges) with the default kernel, "
        "beside a Numba kernel for general graphs: path-edge-steps per second, first-call time "
        "and peak memory, and two reference runs beside the XLA program (`benchmarks/scale.py`)."
    ),
    "scale_thresholds": (
        "Mean-square thresholds against graph size: the Markov Newton root find on the compiled "
        "operator against the previous root finder, and the i.i.d. method with and without the "
        "bracket's radii (`benchmarks/scale_thresholds.py`)."
    ),
    "tree_thresholds": (
        "Thresholds, radii and gradients of directed trees taken block by block, against the "
        "whole operator on the same models in the same run (`benchmarks/tree_thresholds.py`)."
    ),
    "cluster_thresholds": (
        "Thresholds and radii of clusters under a leader group (components of several nodes "
        "downstream, each by its grounded block) against the whole operator on the same "
        "models in the same run (`benchmarks/tree_thresholds.py --family clusters`)."
    ),
    "guided_scale": (
        "The guided estimator on larger graphs: time and CPU time to 1% and 0.2% relative "
        "standard error of this tree's default sampler beside an earlier tree's default in the "
        "same run (rows `tree`, `commit`, `round`), and Markov runs guided without mode tables "
        "(`benchmarks/guided_scale.py`)."
    ),
    "guided_markov_exact": (
        "Exact E||d(k)||^2 of the Markov reference case, cached for `guided_scale.py`."
    ),
    "tail_calibration": (
        "The tail diagnostic k_hat against exact values: of the intervals that miss by more "
        "than 3 se, the share it flags; of those that cover, the share it leaves quiet "
        "(`benchmarks/tail_calibration.py`)."
    ),
    "tail_overhead": (
        "Plain Monte Carlo with and without the tail diagnostic, interleaved in one process "
        "(`benchmarks/tail_overhead.py`)."
    ),
    "graph_inputs": (
        "Graph families and edge-list files at scale against the previous edge-by-edge "
        "construction (`benchmarks/graph_inputs.py`)."
    ),
    "compile_draws": (
        "First call (compilation included) of the written-out XLA program with the edge draws' "
        "thresholds as host tables against thresholds computed inside the program, with the "
        "kernels of each optimized program (`benchmarks/compile_draws.py`)."
    ),
    "startup": (
        "Start-up time of a fresh process (`import ml_dtypes`, `import jaxcons`, "
        "`jaxcons --help`) with the installed ml_dtypes beside another release "
        "(`benchmarks/startup.py`)."
    ),
    "scaling": (
        "The same Monte Carlo run on 1 device, 2 host devices and 2 processes: bitwise equal "
        "results and the speed-ups (`benchmarks/scaling.py`)."
    ),
}


# ------------------------------------------------------------------------- formatting
def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.4e}"
        return f"{v:.6g}"
    if isinstance(v, str):
        return v.replace("|", "\\|").replace("\n", " ")
    if isinstance(v, (list, dict)) and not (
        isinstance(v, list) and all(not isinstance(x, (dict, list)) for x in v)
    ):
        small = _compact(v)
        if small is not None:
            return f"`{small}`"
    if isinstance(v, list):
        if all(not isinstance(x, (dict, list)) for x in v):
            if len(v) <= 6:
                return "[" + ", ".join(_fmt(x) for x in v) + "]"
            return f"{len(v)} values, {_fmt(v[0])} … {_fmt(v[-1])}"
        return f"{len(v)} entries"
    if isinstance(v, dict):
        return f"{len(v)} keys"
    return str(v)


def _compact(v) -> str | None:
    """Compact JSON of a small list or dict (at most 60 characters), else None."""
    try:
        text = json.dumps(v, separators=(", ", ": "))
    except (TypeError, ValueError):
        return None
    return text if len(text) <= 60 else None


def _scalar(v) -> bool:
    """Shown in one table cell: a number, a string, a flat list, or a small list/dict."""
    if not isinstance(v, (dict, list)):
        return True
    if isinstance(v, list) and all(not isinstance(x, (dict, list)) for x in v):
        return True
    return _compact(v) is not None


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def _labels(recs: list[dict], cols: list[str]) -> list[str]:
    """Names for records: the first one or two identifying (integer or text) keys that tell
    them apart, else their positions."""
    ids = [c for c in cols if all(isinstance(r.get(c), (int, str)) for r in recs)]
    ids = [c for c in ids if not any(isinstance(r.get(c), bool) for r in recs)]
    for group in [[c] for c in ids] + [[a, b] for i, a in enumerate(ids) for b in ids[i + 1 :]]:
        labs = [", ".join(f"{c} = {_fmt(r.get(c))}" for c in group) for r in recs]
        if len(set(labs)) == len(labs):
            return labs
    return [f"[{i}]" for i in range(len(recs))]


def _flat(rec: dict) -> dict:
    """A record with its nested dicts of scalars flattened into `key.sub` entries."""
    out: dict = {}
    for key, val in rec.items():
        if isinstance(val, dict) and val and all(_scalar(v) for v in val.values()):
            out.update({f"{key}.{k}": v for k, v in val.items()})
        else:
            out[key] = val
    return out


def _records(recs: list[dict], labels: list[str] | None = None) -> list[str]:
    """A table of records: one row per record, or, for a few wide records, one column each."""
    recs = [_flat(r) for r in recs]
    cols: list[str] = []
    for r in recs:
        for key, val in r.items():
            if _scalar(val) and key not in cols:
                cols.append(key)
    if labels is None:
        labels = _labels(recs, cols)
    out: list[str] = []
    if len(recs) > 1:  # a value shared by every record is said once, above the table
        same = [c for c in cols if len({_fmt(r.get(c)) for r in recs}) == 1]
        if same and len(same) < len(cols):
            out += ["All: " + ", ".join(f"`{c}` = {_fmt(recs[0].get(c))}" for c in same) + ".", ""]
            cols = [c for c in cols if c not in same]
    if len(cols) > len(recs) and len(recs) <= 16:  # few wide records: one column each
        header = ["key"] + labels
        rows = [[f"`{c}`"] + [_fmt(r.get(c)) for r in recs] for c in cols]
        return out + _table(header, rows)
    header = [""] + cols
    rows = [[lab] + [_fmt(r.get(c)) for c in cols] for lab, r in zip(labels, recs, strict=True)]
    return out + _table(header, rows)


def _render(obj, level: int, name: str = "") -> list[str]:
    """Markdown for a JSON value: scalars as a key/value table, then nested parts."""
    out: list[str] = []
    h = "#" * min(level, 6)
    if isinstance(obj, list):
        if obj and all(isinstance(x, dict) for x in obj):
            out += _records(obj)
            for i, x in enumerate(obj):  # nested parts of each record
                for key, val in _flat(x).items():
                    if not _scalar(val):
                        label = f"{name}[{i}].{key}"
                        out += [f"{'#' * min(level, 6)} `{label}`", ""]
                        out += _render(val, level + 1, label)
        else:
            out += [f"`{name}`: {_fmt(obj)}", ""]
        return out
    if not isinstance(obj, dict):
        return [f"`{name}`: {_fmt(obj)}", ""]
    scalars = [(k, v) for k, v in obj.items() if _scalar(v)]
    nested = [(k, v) for k, v in obj.items() if not _scalar(v)]
    if scalars:
        out += _table(["key", "value"], [[f"`{k}`", _fmt(v)] for k, v in scalars])
    for key, val in nested:
        label = f"{name}.{key}" if name else key
        out += [f"{h} `{label}`", ""]
        if (
            isinstance(val, dict)
            and val
            and all(isinstance(x, dict) for x in val.values())
            and any(any(_scalar(y) for y in x.values()) for x in val.values())
        ):
            out += _records(list(val.values()), labels=[f"`{k}`" for k in val])
            for k, x in val.items():
                for kk, vv in _flat(x).items():
                    if not _scalar(vv):
                        out += _render(vv, level + 1, f"{label}.{k}.{kk}")
        else:
            out += _render(val, level + 1, label)
    return out


def benchmark_markdown() -> str:
    files = sorted(RESULTS.glob("*.json"))
    if not files:
        return "No results file is present in `benchmarks/results/`.\n"
    out: list[str] = []
    for path in files:
        out += [f"## `{path.name}`", ""]
        desc = DESCRIPTIONS.get(path.stem)
        if desc:
            out += [desc, ""]
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            out += [f"This file could not be read as JSON ({type(exc).__name__}).", ""]
            continue
        out += _render(doc, 3)
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------- API
def public_names() -> dict[str, list[str]]:
    """Private module (e.g. `_simulate`) -> public names re-exported by `jaxcons/__init__.py`."""
    tree = ast.parse(INIT.read_text())
    by_module: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            for alias in node.names:
                name = alias.asname or alias.name
                if name.startswith("_"):
                    continue
                mod = node.module.split(".")[0]
                by_module.setdefault(mod, []).append(name)
    return by_module


def api_markdown(spec: str, claimed: set[str]) -> str:
    by_module = public_names()
    wanted = spec.split()
    if wanted == ["*"]:
        mods = [m for m in by_module if m not in claimed]
    else:
        mods = [m for m in wanted if m in by_module]
    out: list[str] = []
    for mod in mods:
        kinds = _kinds(mod)
        # functions first, then classes, error classes last; source order within each kind
        names = sorted(by_module[mod], key=lambda n: _KIND_ORDER[kinds.get(n, "function")])
        for name in names:
            out += [f"::: jaxcons.{name}", ""]
    return "\n".join(out) if out else "(No public name comes from these modules.)\n"


_KIND_ORDER = {"function": 0, "class": 1, "error": 2}


def _kinds(mod: str) -> dict[str, str]:
    """Name -> `"function"`, `"class"` or `"error"` for the top-level definitions of the
    private module or package `mod` (read from the source; nothing is imported). A class is
    an error when it derives, directly or through a class of the same files, from a name
    ending in `Error`, `Exception` or `Warning`."""
    base = INIT.parent / mod
    files = sorted(base.rglob("*.py")) if base.is_dir() else [base.with_suffix(".py")]
    bases: dict[str, list[str]] = {}
    kinds: dict[str, str] = {}
    for path in files:
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef):
                names = []
                for b in node.bases:
                    names.append(b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", ""))
                bases[node.name] = names
                kinds[node.name] = "class"
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                kinds.setdefault(node.name, "function")

    def is_error(name: str, seen: frozenset = frozenset()) -> bool:
        if name.endswith(("Error", "Exception", "Warning")):
            return True
        return any(b not in seen and is_error(b, seen | {name}) for b in bases.get(name, ()))

    for name in bases:
        if is_error(name):
            kinds[name] = "error"
    return kinds


def _claimed_modules(docs_dir: Path) -> set[str]:
    claimed: set[str] = set()
    for page in (docs_dir / "api").glob("*.md"):
        for m in _API.finditer(page.read_text()):
            if m.group(1).split() != ["*"]:
                claimed.update(m.group(1).split())
    return claimed


# ------------------------------------------------------------------------------- CLI
def cli_markdown() -> str:
    import os
    import sys

    if str(ROOT / "src") not in sys.path:
        sys.path.insert(0, str(ROOT / "src"))
    from jaxcons._cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "80"
    try:
        parser = build_parser()
        out = ["```text", "$ jaxcons --help", parser.format_help().rstrip(), "```", ""]
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        for name, sp in sub.choices.items():
            out += [f"## `jaxcons {name}`", "", "```text", sp.format_help().rstrip(), "```", ""]
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(out)


# --------------------------------------------------------------------------- formulas
_MATH = re.compile(
    r'<span class="arithmatex">\\\((.*?)\\\)</span>|<div class="arithmatex">\\\[(.*?)\\\]</div>',
    re.S,
)


def _mathml(match: re.Match) -> str:
    import html

    from latex2mathml.converter import convert

    inline, block = match.group(1), match.group(2)
    tex = html.unescape(inline if inline is not None else block).strip()
    try:
        return convert(tex, display="inline" if inline is not None else "block")
    except Exception:  # noqa: BLE001 - leave the formula as its source text
        return match.group(0)


_DOUBLE_STRUCK_EXCEPTIONS = {"C": "ℂ", "H": "ℍ", "N": "ℕ", "P": "ℙ", "Q": "ℚ", "R": "ℝ", "Z": "ℤ"}
_VARIANT = re.compile(r'<(mi|mn) mathvariant="(double-struck|bold)">([A-Za-z0-9])</\1>')


def _styled(match: re.Match) -> str:
    """MathML Core renders `mathvariant` only as "normal": use the styled Unicode letters."""
    tag, variant, ch = match.groups()
    if variant == "double-struck" and ch.isupper():
        styled = _DOUBLE_STRUCK_EXCEPTIONS.get(ch) or chr(0x1D538 + ord(ch) - ord("A"))
    elif variant == "bold" and ch.isdigit():
        styled = chr(0x1D7CE + int(ch))
    elif variant == "bold" and ch.isupper():
        styled = chr(0x1D400 + ord(ch) - ord("A"))
    elif variant == "bold":
        styled = chr(0x1D41A + ord(ch) - ord("a"))
    else:
        return match.group(0)
    return f"<{tag}>{styled}</{tag}>"


def formulas_to_mathml(page_html: str) -> str:
    return _VARIANT.sub(_styled, _MATH.sub(_mathml, page_html))


# ------------------------------------------------------------------------- mkdocs hook
def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 - mkdocs hook signature
    if _BENCH in markdown:
        markdown = markdown.replace(_BENCH, benchmark_markdown())
    if "<!-- cli-help -->" in markdown:
        markdown = markdown.replace("<!-- cli-help -->", cli_markdown())
    if "<!-- api:" in markdown:
        claimed = _claimed_modules(Path(config["docs_dir"]))
        markdown = _API.sub(lambda m: api_markdown(m.group(1), claimed), markdown)
    return markdown


class _DoctestFence(Preprocessor):
    """Wrap runs of `>>>` lines (with their continuation and output lines) in a code fence."""

    def run(self, lines):
        out, fence, in_doctest = [], None, False
        for line in lines:
            stripped = line.lstrip()
            if fence is None and not in_doctest and stripped.startswith(("```", "~~~")):
                fence = stripped[:3]
                out.append(line)
                continue
            if fence is not None:
                if stripped.startswith(fence):
                    fence = None
                out.append(line)
                continue
            if in_doctest:
                if stripped == "":
                    out += ["```", ""]
                    in_doctest = False
                out.append(line)
                continue
            if stripped.startswith(">>>"):
                indent = line[: len(line) - len(stripped)]
                out += ["", indent + "```pycon"]
                in_doctest = True
            out.append(line)
        if in_doctest:
            out.append("```")
        return out


class DoctestFenceExtension(Extension):
    def extendMarkdown(self, md):  # noqa: N802 - Markdown's API
        md.preprocessors.register(_DoctestFence(md), "jaxcons_doctest_fence", 40)


def on_page_content(html, page, config, files):  # noqa: ARG001 - mkdocs hook signature
    return formulas_to_mathml(html) if "arithmatex" in html else html


@event_priority(100)  # before mkdocstrings reads the Markdown extensions
def on_config(config):
    config.markdown_extensions.append(DoctestFenceExtension())
    return config
