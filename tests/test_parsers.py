"""Property tests of the command line's parsers: lists of numbers, counts, grids, ranges."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxcons import InputError
from jaxcons._cli._options import parse_count, parse_float, parse_floats, parse_positive
from jaxcons._cli.lyapunov import parse_grid, parse_range

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
spaces = st.sampled_from(["", " ", "  ", "\t"])


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=1, max_size=12), st.data())
def test_lists_round_trip_exactly_in_float64(values, data):
    pads = [(data.draw(spaces), data.draw(spaces)) for _ in values]
    text = ",".join(f"{a}{v!r}{b}" for v, (a, b) in zip(values, pads, strict=True))
    assert parse_floats(text, "--x0") == values  # repr round-trips: no float32 anywhere


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=1, max_size=8), st.data())
def test_an_empty_item_anywhere_is_refused_naming_the_option_and_the_item(values, data):
    items = [repr(v) for v in values]
    k = data.draw(st.integers(0, len(items)))
    items.insert(k, data.draw(spaces))
    text = ",".join(items)
    with pytest.raises(InputError) as info:
        parse_floats(text, "--tau-seq")
    msg = str(info.value)
    assert msg.startswith(f"--tau-seq: item {k + 1} of {len(items)} ") and "empty" in msg


@given(spaces)
def test_an_empty_list_is_refused(text):
    with pytest.raises(InputError, match="--q must not be empty"):
        parse_floats(text, "--q")


@given(st.lists(finite, min_size=0, max_size=4), st.text("abcxyz!@", min_size=1, max_size=4))
def test_a_word_is_refused_and_quoted(values, word):
    text = ",".join([repr(v) for v in values] + [word])
    with pytest.raises(InputError, match="--x0 must be comma-separated numbers"):
        parse_floats(text, "--x0")


@settings(max_examples=300)
@given(st.integers(-(10**30), 10**30))
def test_counts_in_full_are_exact_integers(n):
    assert parse_count(str(n)) == n


@settings(max_examples=300)
@given(st.integers(0, 10**15), st.integers(0, 15))
def test_counts_in_scientific_notation_are_accepted_when_integral(mantissa, exp):
    value = mantissa * 10**exp
    text = f"{mantissa}e{exp}"
    if value <= 2**53:
        assert parse_count(text) == value
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="too large"):
            parse_count(text)


@given(
    st.floats(allow_nan=False, allow_infinity=False, min_value=-1e15, max_value=1e15).filter(
        lambda x: not float(x).is_integer()
    )
)
def test_fractional_counts_are_refused(x):
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer"):
        parse_count(repr(x))


@pytest.mark.parametrize("text", ["", "nan", "inf", "-inf", "1e400", "ten", "1,000", "0x10"])
def test_non_counts_are_refused(text):
    with pytest.raises(argparse.ArgumentTypeError):
        parse_count(text)


@given(finite)
def test_floats_parse_exactly_and_positives_are_positive(x):
    assert parse_float(repr(x)) == x
    if x > 0:
        assert parse_positive(repr(x)) == x
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="> 0"):
            parse_positive(repr(x))


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "", "one"])
def test_non_finite_floats_are_refused(text):
    with pytest.raises(argparse.ArgumentTypeError):
        parse_float(text)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(min_value=1e-6, max_value=1e6),
    st.floats(min_value=1e-6, max_value=1e6),
    st.integers(2, 500),
)
def test_grid_is_linspace_with_both_ends(a, b, n):
    lo, hi = min(a, b), max(a, b)
    text = f"{lo!r}:{hi!r}:{n}"
    if not lo < hi:
        with pytest.raises(InputError, match="need 0 < LO < HI"):
            parse_grid(text)
        return
    grid = parse_grid(text)
    assert grid.shape == (n,) and grid[0] == lo and grid[-1] == hi
    assert np.all(np.diff(grid) > 0) or math.isclose(lo, hi)
    assert parse_grid(f"{lo!r}:{hi!r}:{n}e0").tolist() == grid.tolist()  # the count as 2e1


@given(st.floats(allow_nan=False), st.floats(allow_nan=False))
def test_range_needs_0_lo_hi_finite(lo, hi):
    text = f"{lo!r}:{hi!r}"
    if 0 < lo < hi < math.inf:
        assert parse_range(text) == (lo, hi)
    else:
        with pytest.raises(InputError, match="--range"):
            parse_range(text)


@pytest.mark.parametrize("text", ["1", "1:2:3", "a:b", ":", "1:", ""])
def test_malformed_ranges_are_refused(text):
    with pytest.raises(InputError, match="--range must be LO:HI"):
        parse_range(text)


# ------------------------------------------------------------------ the library's input helpers
@pytest.mark.parametrize(
    "value,match",
    [
        ("5,2,1,1", "x0 must be numbers .* got the string '5,2,1,1'"),
        ([1, 2], r"x0 must have shape \(4,\)"),
        ([1, 2, 3, float("inf")], r"x0 must be finite, got inf \(index 3\)"),
        (["a", "b", "c", "d"], "x0 must be real numbers"),
        ([1 + 2j, 0, 0, 0], "x0 must be real numbers"),
    ],
)
def test_check_vector_names_the_argument(value, match):
    from jaxcons._validate import check_vector

    with pytest.raises(InputError, match=match):
        check_vector("x0", value, 4)


@given(st.lists(finite, min_size=1, max_size=6))
def test_as_float_array_keeps_float64_values_exactly(values):
    import jax

    from jaxcons._validate import as_float_array

    with jax.enable_x64(False):  # whatever the flag: parameters live in float64 on the host
        arr = as_float_array(values)
    assert isinstance(arr, np.ndarray) and arr.dtype == np.float64 and arr.tolist() == values


# ------------------------------------------------------------------------- strict numbers
number_text = st.text(alphabet="0123456789.eE+-_ ", max_size=10)


@settings(max_examples=2000, deadline=None)
@given(number_text)
def test_parse_number_is_float_without_python_only_forms(text):
    """`parse_number` accepts exactly what `float` accepts, minus digit separators; same value."""
    from jaxcons._validate import parse_number

    try:
        want = float(text)
    except ValueError:
        want = None
    if "_" in text:
        want = None
    try:
        got = parse_number(text)
    except ValueError:
        got = None
    assert (got is None) == (want is None), text
    if got is not None:
        assert float(got) == want
        assert isinstance(got, int) == text.strip().lstrip("+-").isdigit()


@pytest.mark.parametrize("text", ["1_0", "1_000.5", "١٢", "１", "0x10", "1e", "--1", "1,5"])
def test_python_only_and_foreign_number_forms_are_refused_by_every_parser(text):
    with pytest.raises(InputError):
        parse_floats(text if "," not in text else text + "x", "--q")
    for parse in (parse_count, parse_float):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
