"""Results for the usual tools: the JSON table layout, pandas, CSV, reprs."""

from __future__ import annotations

import dataclasses
import io
import json
import math

import numpy as np
import pandas as pd
import pytest

import jaxcons as jc
from jaxcons._cli import main

SIM = [
    "simulate",
    "--graph",
    "paper4",
    "--q",
    "0.5",
    "--tau",
    "1.0",
    "--x0",
    "5,2,1,1",
    "--paths",
    "2000",
    "--steps",
    "6",
    "--seed",
    "1",
    "--quiet",
]


@pytest.fixture(scope="module")
def result():
    return jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5),
        1.0,
        [5, 2, 1, 1],
        paths=2000,
        steps=6,
        seed=1,
        progress=False,
    )


def _with_nonfinite(r):
    """The same result with inf, -inf and nan planted in a float column."""
    col = r.mean_X2.copy()
    col[2], col[3], col[4] = np.inf, -np.inf, np.nan
    return dataclasses.replace(r, mean_X2=col)


def test_cli_json_loads_with_read_json_numeric_columns(tmp_path):
    path = tmp_path / "out.json"
    assert main(SIM + ["--exact", "on", "--json", str(path)]) == 0
    df = pd.read_json(path, orient="table")
    assert df.index.name == "k" and list(df.index) == list(range(7))
    for col in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
        assert pd.api.types.is_float_dtype(df[col]), col
    assert pd.api.types.is_integer_dtype(df["n_finite"])
    # the exact columns are in the file as in the Python result (fixed x0: computed)
    for col in ("exact_d2", "exact_X2_lo", "exact_X2_hi"):
        assert pd.api.types.is_float_dtype(df[col]), col
    np.testing.assert_allclose(df["exact_X2_lo"], df["exact_d2"] / 4, rtol=1e-12)
    np.testing.assert_allclose(df["exact_X2_hi"], 2 * df["exact_d2"], rtol=1e-12)
    # k = 0 is deterministic: x0 = [5, 2, 1, 1], X = 4, ||d||^2 = 9.75 + ... exactly
    x0 = np.array([5.0, 2, 1, 1])
    assert df.loc[0, "mean_X2"] == 16.0
    assert df.loc[0, "mean_d2"] == pytest.approx(float(np.sum((x0 - x0.mean()) ** 2)), rel=1e-12)
    assert df.loc[0, "exact_d2"] == pytest.approx(df.loc[0, "mean_d2"], rel=1e-12)
    # the same frame without pandas' reader
    doc = json.loads(path.read_text())
    df2 = pd.DataFrame(doc["data"]).set_index("k")
    text = jc.SimulationResult.STRING_SERIES  # the trust statuses: strings, one per step
    assert all(pd.api.types.is_numeric_dtype(df2[c]) for c in df2.columns if c not in text)
    assert {f["name"]: f["type"] for f in doc["schema"]["fields"]}["trust_d2"] == "string"
    assert set(df2["trust_d2"]) <= {"checked", "diagnosed", "unreliable"}
    assert doc["metadata"]["paths"] == 2000 and doc["estimator"] in ("plain", "guided")


def test_json_equals_python_result_exactly(tmp_path, result):
    path = tmp_path / "out.json"
    assert main(SIM + ["--json", str(path)]) == 0
    back = jc.SimulationResult.from_dict(json.loads(path.read_text()))
    for name in jc.SimulationResult.SERIES:
        np.testing.assert_array_equal(getattr(back, name), getattr(result, name), err_msg=name)
    # read by pandas with exact float parsing: bit-for-bit the Python result's frame
    df = pd.read_json(path, orient="table", precise_float=True)
    ours = result.to_dataframe()
    # strict JSON has no infinities: pandas' reader gives NaN for a null (k_hat is -inf where
    # the largest contributions are all equal); from_dict restores them from "nonfinite"
    ours = ours.replace([np.inf, -np.inf], np.nan)
    pd.testing.assert_frame_equal(df[ours.columns], ours, check_exact=True)


def test_dict_round_trip_with_nonfinite_is_strict_json(result):
    r = _with_nonfinite(result)
    doc = r.to_dict()
    text = json.dumps(doc, allow_nan=False)  # strict JSON: raises on inf/nan
    assert [row["mean_X2"] for row in doc["data"]][2:5] == [None, None, None]
    assert doc["nonfinite"]["mean_X2"] == {"2": "inf", "3": "-inf", "4": "nan"}
    back = jc.SimulationResult.from_dict(json.loads(text))
    np.testing.assert_array_equal(back.mean_X2, r.mean_X2)  # inf, -inf and nan restored
    assert back.to_dict() == doc
    # pandas reads the nulls as NaN in a float column, never as text
    df = pd.read_json(io.StringIO(text), orient="table")
    assert pd.api.types.is_float_dtype(df["mean_X2"])
    assert df["mean_X2"].isna().tolist()[2:5] == [True, True, True]
    # every null in the table has its entry under "nonfinite", and only those
    nulls = {(c, str(row["k"])) for row in doc["data"] for c, v in row.items() if v is None}
    listed = {(c, k) for c, m in doc["nonfinite"].items() for k in m}
    assert nulls == listed


def test_to_dataframe_columns_and_values(result):
    df = result.to_dataframe()
    assert len(df) == result.steps + 1 and df.index.name == "k"
    assert list(df.columns) == [c for c in result.columns() if c != "k"]
    np.testing.assert_array_equal(df["mean_d2"].to_numpy(), result.mean_d2)
    assert df.attrs["metadata"]["seed"] == 1
    r = _with_nonfinite(result)
    col = r.to_dataframe()["mean_X2"].to_numpy()
    assert col[2] == math.inf and col[3] == -math.inf and math.isnan(col[4])


def test_to_dataframe_without_pandas_names_the_fix(result, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("No module named 'pandas'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match="pip install pandas"):
        result.to_dataframe()


def test_csv_reads_back_exactly(result):
    r = _with_nonfinite(result)
    df = pd.read_csv(io.StringIO(r.to_csv()), index_col="k")
    assert pd.api.types.is_float_dtype(df["mean_X2"])
    pd.testing.assert_frame_equal(
        df, r.to_dataframe().set_axis(df.index), check_exact=False, rtol=1e-15, check_dtype=False
    )


def test_reprs_are_short_and_show_values(result):
    text = repr(result)
    assert len(text) < 300 and "\n" not in text
    assert "estimator=" in text and "paths=2000" in text and "steps=6" in text
    assert f"{result.mean_X2[-1]:.4g}" in text
    assert "array" not in text and "[" in text  # the exact bracket, not an array dump


def test_model_reprs_show_values():
    m = jc.IIDModel(jc.paper4(), 0.5)
    assert repr(m) == ("IIDModel(graph=Graph(n=4, edges=4), q=[0.5, 0.5, 0.5, 0.5], draw_group=2)")
    text = repr(jc.MarkovModel(jc.cycle(12), p=0.6, q=0.9))
    assert "p=[0.6, 0.6" in text and "(12 values)" in text and "f64[" not in text
    assert len(text) < 250
