"""The public API's names: one meaning per prefix, and deprecated names that still resolve."""

import pytest

import jaxcons as jc

DEPRECATED = [
    ("as_bounds", "almost_sure_bounds"),
    ("as_verdict", "almost_sure_verdict"),
    ("AsBounds", "AlmostSureBounds"),
]


def test_tilde_tau_dagger_is_deprecated_for_tau_dagger_and_keeps_its_check():
    markov = jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9)
    with pytest.warns(DeprecationWarning, match="jaxcons.tau_dagger"):
        old = jc.tilde_tau_dagger
    assert old(markov).tau == jc.tau_dagger(markov).tau
    assert "tilde_tau_dagger" not in dir(jc)
    with pytest.raises(jc.ModelError, match="MarkovModel"):
        old(jc.IIDModel(jc.cycle(3), 0.6))


@pytest.mark.parametrize(("old", "new"), DEPRECATED)
def test_deprecated_names_resolve_with_a_warning(old, new):
    with pytest.warns(DeprecationWarning, match=f"jaxcons.{new}"):
        obj = getattr(jc, old)
    assert obj is getattr(jc, new)
    assert old not in dir(jc)  # not advertised


def test_deprecated_bounds_give_the_same_numbers():
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.warns(DeprecationWarning):
        old = jc.as_bounds(m)
    assert old.to_dict() == jc.almost_sure_bounds(m).to_dict()


def test_graph_from_spec_is_deprecated_for_the_function():
    with pytest.warns(DeprecationWarning, match="jaxcons.from_spec"):
        g = jc.Graph.from_spec("cycle:5")
    assert g.edges == jc.from_spec("cycle:5").edges


def test_as_prefix_means_coerce_only():
    """`as_*` coerces its argument (`as_graph`, `as_schedule`); nothing else public uses it."""
    public = [n for n in dir(jc) if not n.startswith("_")]
    assert sorted(n for n in public if n.lower().startswith("as_")) == ["as_graph", "as_schedule"]
    assert jc.as_graph(jc.cycle(4)) is not None and "almost_sure_bounds" in public


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'as_nothing'"):
        jc.as_nothing  # noqa: B018


def test_the_suite_runs_the_default_configuration():
    """Unmarked tests see what users get: x64 off, so float arrays are float32."""
    import jax
    import jax.numpy as jnp

    assert not jax.config.jax_enable_x64
    assert jnp.asarray(1.0).dtype == jnp.float32


@pytest.mark.float64
def test_the_float64_marker_enables_x64_for_its_test():
    import jax
    import jax.numpy as jnp

    assert jax.config.jax_enable_x64
    assert jnp.asarray(1.0).dtype == jnp.float64


def test_a_named_tile_kernel_with_the_guided_estimator_is_refused():
    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=64, steps=3, progress=False)
    why = "runs the plain estimator only" if jc.native_status().available else "cannot run"
    with pytest.raises(jc.InputError, match=f"kernel='native' {why}"):
        jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], estimator="guided", kernel="native", **kw)
    r = jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], estimator="guided", kernel="xla", **kw)
    assert r.estimator == "guided" and r.metadata["kernel"] == "xla"


def test_every_error_type_is_defined_in_one_module():
    """All public error classes come from `jaxcons._errors`, and no other module of the
    package defines an exception class that API users could meet (private helper exceptions,
    which never leave their module, and the command line's syntax error, which its entry point
    turns into one line and exit status 2, excepted)."""
    import ast
    import inspect
    from pathlib import Path

    public = [
        obj
        for name in dir(jc)
        if not name.startswith("_")
        and inspect.isclass(obj := getattr(jc, name))
        and issubclass(obj, BaseException)
    ]
    assert len(public) >= 10
    assert {c.__module__ for c in public} == {"jaxcons._errors"}, {
        c.__name__: c.__module__ for c in public
    }
    src = Path(jc.__file__).parent
    stray = []
    for path in src.rglob("*.py"):
        if path.name == "_errors.py" or path.relative_to(src).parts[0] == "_cli":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                bases = {getattr(b, "id", getattr(b, "attr", "")) for b in node.bases}
                if any(b.endswith(("Error", "Exception")) for b in bases):
                    stray.append(f"{path.relative_to(src)}:{node.name}")
    assert not stray, stray


def test_a_new_model_needs_only_the_public_extension_names():
    """The example model of the test suite imports nothing private: `jaxcons` and
    `jaxcons.extend` are the whole extension surface, and every name of `jaxcons.extend`
    is what its `__all__` says."""
    import ast
    from pathlib import Path

    import jaxcons.extend as ext

    src = (Path(__file__).parent / "node_failure_model.py").read_text()
    mods = {
        n.module for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ImportFrom) and n.module
    }
    assert {m for m in mods if m.startswith("jaxcons")} <= {"jaxcons", "jaxcons.extend"}, mods
    assert sorted(ext.__all__) == sorted(n for n in vars(ext) if not n.startswith("_"))
    assert ext.AbstractNetworkModel is jc.AbstractNetworkModel and ext.Graph is jc.Graph
