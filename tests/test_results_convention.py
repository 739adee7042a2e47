"""Every public result follows one convention: a frozen record with `to_dict()` (JSON-ready),
`columns()` (equal-length 1-D columns) and `to_dataframe()` (those columns as a DataFrame,
the rest of the document in `attrs`)."""

from __future__ import annotations

import dataclasses
import inspect
import json

import numpy as np
import pandas as pd
import pytest

import jaxcons as jc
from jaxcons._results import AbstractResult, jsonable, record_dict

MODEL = jc.IIDModel(jc.paper4(), 0.5)
# a Markov model (its gradient has the d_p column) on the smallest network: the derivative's
# program compiles fastest
MARKOV = jc.MarkovModel(jc.complete(2), p=0.3, q=0.8)
X0 = [5.0, 2.0, 1.0, 1.0]
# steps a multiple of the renormalisation period and no burn-in: one scan per Lyapunov program
LYAP = dict(paths=32, steps=32, burn_in=0)


def _instances():
    """One instance of every public result type, from the cheapest call that returns it."""
    bounds = jc.almost_sure_bounds(MODEL)
    # the scan has as many values of tau as `tau_as`'s grid: one shape, one compiled program
    taus = np.linspace(0.3, 1.3, 11)
    cls = jc.classify(MODEL, 0.5, **LYAP)
    scan = jc.lyapunov_scan(MODEL, taus, **LYAP)
    return {
        "Bound": bounds.tau_indegree,
        "AlmostSureBounds": bounds,
        "Verdict": cls.verdicts[0],
        "Classification": cls,
        "LyapunovResult": scan.results[0],
        "LyapunovScan": scan,
        "TauAsResult": jc.tau_as(MODEL, grid=len(taus), **LYAP),
        "ThresholdResult": jc.tau_dagger(MODEL),
        "ThresholdGradient": jc.threshold_gradient(MARKOV),
        "SpectralRadius": jc.spectral_radius(MODEL, 0.5),
        "SecondMoments": jc.exact_second_moments(MODEL, 0.5, X0, 6),
        "SpanningTreeInfo": jc.paper4().spanning_tree(),
        # no optimisation step: the record of the uniform start, without compiling the step
        "DesignResult": jc.design_reliabilities(MODEL, 2.0, steps=0),
        "SimulationResult": jc.simulate(
            MODEL, 0.5, X0, paths=256, steps=5, seed=1, progress=False, estimator="plain"
        ),
    }


@pytest.fixture(scope="module")
def instances():
    return _instances()


def _public_result_types():
    out = {}
    for name in (n for n in dir(jc) if not n.startswith("_")):
        obj = getattr(jc, name)
        if inspect.isclass(obj) and not issubclass(obj, BaseException):
            if hasattr(obj, "to_dict") or issubclass(obj, AbstractResult):
                out[name] = obj
    return out


def test_every_public_result_type_is_covered_and_follows_the_convention(instances):
    types = _public_result_types()
    assert set(types) == set(instances), "a public result type without a test instance"
    for name, obj in types.items():
        inst = instances[name]
        assert type(inst) is obj, name
        if name != "SimulationResult":  # a frozen dataclass with its own table methods
            assert issubclass(obj, AbstractResult), name
        for meth in ("to_dict", "columns", "to_dataframe"):
            assert callable(getattr(inst, meth, None)), (name, meth)


@pytest.mark.parametrize(
    "name",
    [
        "Bound", "AlmostSureBounds", "Verdict", "Classification", "LyapunovResult",
        "LyapunovScan", "TauAsResult", "ThresholdResult", "ThresholdGradient",
        "SpectralRadius", "SecondMoments", "SpanningTreeInfo", "DesignResult",
    ],
)  # fmt: skip
def test_documents_tables_and_frames_agree(instances, name):
    r = instances[name]
    doc = r.to_dict()
    text = json.dumps(doc)  # plain data only (non-finite floats allowed, as json writes them)
    assert json.loads(text).keys() == doc.keys()
    cols = r.columns()
    assert cols, name
    lengths = {len(c) for c in cols.values()}
    assert len(lengths) == 1, (name, {k: len(c) for k, c in cols.items()})
    df = r.to_dataframe()
    assert isinstance(df, pd.DataFrame) and list(df.columns) == list(cols)
    assert len(df) == lengths.pop()
    for k, c in cols.items():
        got = df[k].tolist()
        want = list(np.asarray(c, dtype=object)) if not isinstance(c, list) else c
        for g, w in zip(got, want, strict=True):
            if isinstance(w, float) and np.isnan(w):
                assert np.isnan(g)
            elif w is None:
                assert g is None or (isinstance(g, float) and np.isnan(g))
            else:
                assert g == w, (name, k)
    # what is not a column travels in attrs, and nothing is lost
    assert set(df.attrs) | set(cols) >= set(doc)
    with pytest.raises(dataclasses.FrozenInstanceError):  # records are frozen
        setattr(r, dataclasses.fields(r)[0].name, None)


def test_tables_hold_the_results_numbers(instances):
    mo = instances["SecondMoments"]
    df = mo.to_dataframe()
    np.testing.assert_array_equal(df["k"].to_numpy(), np.arange(7))
    np.testing.assert_array_equal(df["d2"].to_numpy(), mo.d2)
    assert np.asarray(mo.to_dict()["dd"]).shape == (7, 4, 4)
    scan = instances["LyapunovScan"]
    np.testing.assert_array_equal(scan.to_dataframe()["lyapunov"].to_numpy(), scan.lyapunov)
    b = instances["AlmostSureBounds"].to_dataframe().set_index("name")
    assert b.loc["tau_indegree", "value"] == instances["AlmostSureBounds"].tau_indegree.value
    tr = instances["ThresholdResult"]
    one = tr.to_dataframe()
    assert len(one) == 1 and one["tau"].iloc[0] == tr.tau and one["method"].iloc[0] == tr.method
    assert tr.to_dict()["bracket"] == list(tr.bracket)
    g = instances["ThresholdGradient"].to_dataframe()
    np.testing.assert_array_equal(g["d_p"].to_numpy(), instances["ThresholdGradient"].d_p)
    cls = instances["Classification"].to_dataframe()
    assert cls["regime"].tolist() == [v.regime for v in instances["Classification"].verdicts]


def test_jsonable_turns_arrays_records_and_scalars_into_plain_data():
    import jax.numpy as jnp

    @dataclasses.dataclass(frozen=True)
    class R:
        a: np.ndarray
        b: tuple
        c: object

    doc = record_dict(R(np.arange(3), (np.float32(1.5), jnp.ones(2)), {"x": np.int64(2)}))
    assert doc == {"a": [0, 1, 2], "b": [1.5, [1.0, 1.0]], "c": {"x": 2}}
    assert json.loads(json.dumps(doc)) == doc
    assert jsonable(np.float64("inf")) == float("inf") and jsonable(jnp.asarray(3)) == 3
