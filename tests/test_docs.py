"""The documentation cannot rot: the site builds with warnings as errors, the API reference covers
every public name, generated pages hold the numbers of the results files, and the docstring
examples run."""

from __future__ import annotations

import argparse
import doctest
import importlib
import json
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import jaxcons

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("mkdocs")
pytest.importorskip("mkdocstrings")
pytest.importorskip("material")
pytest.importorskip("latex2mathml")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-3000:]
    return out


def test_site_builds_strict(site):
    for page in ("index.html", "theory/guided/index.html", "api/simulation/index.html"):
        assert (site / page).is_file(), page


def _hook():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import gen_benchmarks
    finally:
        sys.path.pop(0)
    return gen_benchmarks


def test_api_reference_covers_every_public_name(site):
    gen_benchmarks = _hook()
    html = "".join(p.read_text() for p in (site / "api").rglob("*.html"))
    names = [n for names in gen_benchmarks.public_names().values() for n in names]
    assert "simulate" in names and "SimulationResult" in names
    missing = [n for n in names if f'id="jaxcons.{n}"' not in html]
    assert not missing, missing
    assert 'id="jaxcons.reproduce"' in html


def test_api_signatures_are_formatted_and_functions_come_first(site):
    """Long signatures are broken one argument per line (the docs build formats them); on an
    API page the functions precede the classes; every error class is on the errors page."""
    html = (site / "api" / "simulation" / "index.html").read_text()
    start = html.index('id="jaxcons.simulate"')
    sig = re.sub(r"<[^>]+>", "", html[html.index("doc-signature", start) :])[:2000]
    assert re.search(r"simulate\(\n {4}model,\n {4}schedule,", sig), sig[:300]
    page = (site / "api" / "mean-square" / "index.html").read_text()

    def at(name):
        return page.index(f'id="jaxcons.{name}"')

    assert at("tau_dagger") < at("ThresholdResult") and at("spectral_radius") < at("SpectralRadius")
    errors = (site / "api" / "errors" / "index.html").read_text()
    for name in ("InputError", "ProblemTooLargeError", "CheckpointError", "DistributedError"):
        assert f'id="jaxcons.{name}"' in errors and f'id="jaxcons.{name}"' not in page, name
    extend = (site / "api" / "extend" / "index.html").read_text()
    for name in ("AbstractNetworkModel", "register_analysis_core", "register_tile_kernel"):
        assert f'id="jaxcons.extend.{name}"' in extend, name


def test_readme_throughput_table_is_the_benchmark_json():
    """The README's throughput section is what `mc_throughput.py --markdown` prints from the
    committed results file, line for line (no hand-edited figures)."""
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "mc_throughput.py"),
            "--markdown",
            str(ROOT / "benchmarks" / "results" / "mc_throughput.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    table = proc.stdout.strip()
    assert table.startswith("| case |") and "Paired ratios to the yardstick" in table
    assert table in (ROOT / "README.md").read_text()


def test_benchmark_page_holds_the_results_files(site):
    gen = _hook()
    html = (site / "benchmarks" / "index.html").read_text()
    files = sorted((ROOT / "benchmarks" / "results").glob("*.json"))
    assert files
    for path in files:
        assert path.name in html, path.name
        doc = json.loads(path.read_text())
        # every top-level number of each file appears, as the hook renders it
        nums = [v for v in doc.values() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        for v in nums:
            assert gen._fmt(v) in html, (path.name, v)


def test_cli_page_shows_every_subcommand_and_option(site):
    from jaxcons._cli import build_parser

    html = (site / "guide" / "cli" / "index.html").read_text()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sp in sub.choices.items():
        assert f"jaxcons {name}" in html, name
        for action in sp._actions:
            if action.help == argparse.SUPPRESS:  # hidden (e.g. a retired spelling)
                continue
            for opt in action.option_strings:
                if opt.startswith("--"):
                    assert opt in html, (name, opt)


#: Pointers outside the repository or to a tracker (written split, so that this file does not
#: contain them itself).
OUTSIDE = "shar" + "ed/|MA" + r"TH\.md|\biss" + r"ues? #?\d"


def test_no_file_points_outside_the_repository():
    """No tracked text file names notes outside the repository or a tracker's issue numbers."""
    bad = re.compile(OUTSIDE, re.I)
    listed = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=False
    ).stdout.split()
    if not listed:
        pytest.skip("not a git checkout")
    hits = []
    for name in listed:
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".ipynb", ".toml", ".yml", ".cff", ".txt", ""):
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if bad.search(line):
                hits.append(f"{name}:{i}: {line.strip()[:120]}")
    assert not hits, "\n".join(hits)


def test_docs_and_readme_are_self_contained():
    """No pointer outside the repository, to a tracker's issue numbers, or to how it was made."""
    bad = re.compile(OUTSIDE + r"|\bsessions?\b|\bhelpers?\b", re.I)
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "CITATION.cff", ROOT / "mkdocs.yml"]
    files += [ROOT / "benchmarks" / "README.md"]
    files += [p for p in (ROOT / "docs").rglob("*") if p.suffix in (".md", ".py", ".js", ".yml")]
    hits = []
    for path in files:
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if bad.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_readme_code_fences_are_closed():
    text = (ROOT / "README.md").read_text()
    assert text.count("```") % 2 == 0


# ------------------------------------------------------------------------ docstring examples
def _modules():
    names = ["jaxcons"]
    for info in pkgutil.walk_packages(jaxcons.__path__, "jaxcons."):
        if info.name.split(".")[-1] == "__main__":
            continue
        names.append(info.name)
    return names


def _has_examples(name: str) -> bool:
    mod = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    return any(t.examples for t in finder.find(mod, name))


@pytest.mark.parametrize("name", [n for n in _modules() if _has_examples(n)])
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out: list[str] = []
    for test in finder.find(mod, name):
        if test.examples:
            runner.run(test, out=out.append)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, "".join(out)


def test_readme_cites_the_paper_as_the_docs_do():
    bib = (ROOT / "docs" / "paper.bib").read_text().strip()
    assert bib in (ROOT / "README.md").read_text()
    for field in ("year", "journal", "doi", "author", "title"):
        assert re.search(rf"^\s*{field}\s*=", bib, re.M), field
    cff = (ROOT / "CITATION.cff").read_text()
    assert "preferred-citation:" in cff and "10.48550/arXiv.1503.06714" in cff


def test_readme_figure_and_links_point_into_this_repository():
    """Links and images are relative paths to files of the repository (they work in a clone and
    on the repository's host alike); the only absolute links are the paper's."""
    text = (ROOT / "README.md").read_text()
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    assert "docs/figure_almost_sure.png" in targets
    for url in targets:
        if url.startswith("https://"):
            assert url.startswith("https://arxiv.org/"), url
        else:
            assert (ROOT / url.split("#")[0]).exists(), url


def test_formulas_are_mathml_and_the_site_needs_no_network(site):
    html = (site / "theory" / "guided" / "index.html").read_text()
    assert html.count("<math") > 20 and 'class="arithmatex"' not in html
    for page in site.rglob("*.html"):
        text = page.read_text()
        assert not re.search(r'<(script|link)[^>]+(src|href)="https?://', text), page


def test_references_to_docs_pages_resolve():
    """Code comments and messages that point at `docs/...md` point at pages that exist."""
    missing = []
    for folder in ("src", "tests", "benchmarks", "notebooks"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix not in (".py", ".ipynb", ".md") or not path.is_file():
                continue
            for ref in re.findall(r"docs/\w[\w/.-]*\.md", path.read_text(errors="replace")):
                if not (ROOT / ref).is_file():
                    missing.append(f"{path.relative_to(ROOT)}: {ref}")
    assert not missing, missing
