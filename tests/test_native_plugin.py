"""The native kernel as a plug-in of the plain estimator (`jaxcons._estimators.plain`):
the direction of the imports, the registry of tile kernels, statistics defined in Python only
(`MONOMIALS`), the structured `native_status()`, `jaxcons info`, and the build's checks
(warnings, fallback flags, variants that do not run, the recorded reason of a failed build)."""

from __future__ import annotations

import ast
import ctypes
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _native
from jaxcons._engine.core import tile_run
from jaxcons._engine.rng import Threefry, Xoshiro128pp
from jaxcons._estimators import plain
from jaxcons._estimators.base import Column, TileContext
from jaxcons._estimators.plain import PlainEstimator, TileKernel

SRC = Path(jc.__file__).resolve().parent
HAVE_COMPILER = any(shutil.which(c) for c in ("c++", "g++", "clang++"))
X86 = platform.machine().lower() in ("x86_64", "amd64")
needs_native = pytest.mark.skipif(
    not _native.available(), reason=f"native kernel: {_native.native_status()}"
)


def _imports(path: Path) -> list[tuple[str, tuple[str, ...], int]]:
    """`(module, names, level)` of every import in the file, function-local ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            out.append((node.module or "", tuple(a.name for a in node.names), node.level))
        elif isinstance(node, ast.Import):
            out += [(a.name, (), 0) for a in node.names]
    return out


# ------------------------------------------------------------------------ dependency direction
def test_the_plain_estimator_does_not_import_the_native_kernel():
    for mod, names, _ in _imports(SRC / "_estimators" / "plain.py"):
        assert "_native" not in mod and "_native" not in names, (mod, names)


def test_the_native_kernel_uses_no_private_helper_of_the_models():
    """`_native` reads the models through public methods and documented functions only."""
    for f in (SRC / "_native").glob("*.py"):
        for mod, names, _ in _imports(f):
            if "_network" in mod:
                private = [n for n in names if n.startswith("_")]
                assert not private, (f.name, mod, private)


def test_the_native_kernel_registers_itself():
    assert isinstance(plain.TILE_KERNELS["native"], _native.NativeKernel)
    assert list(plain.TILE_KERNELS)[:1] == ["xla"]
    assert plain.kernel_names() == ("auto", "native", "xla")
    with pytest.raises(ValueError, match="kernel must be one of native, xla, got 'nope'"):
        plain.tile_kernel("nope")
    with pytest.raises(TypeError):
        plain.register_tile_kernel(object())


class _Recording(TileKernel):
    """A tile kernel that leaves every tile to the scan and records that it was asked."""

    name = "recording"
    auto = True

    def __init__(self, covers=True):
        self.calls = 0
        self.covers = covers

    def unsupported_reason(self, model, dtype, rng):
        return None if self.covers else "it covers nothing"

    def describe(self):
        return "recording (test)"

    def record(self):
        return {"calls": self.calls}

    def run(self, est, ctx):
        self.calls += 1
        return None


def test_simulate_resolves_kernels_through_the_registry(monkeypatch):
    """A registered kernel is taken by name and (alone besides xla) by auto; its description
    goes into the metadata; a kernel that does not cover the run is refused by name, and auto
    passes it over."""
    rec = _Recording()
    monkeypatch.setitem(plain.TILE_KERNELS, "recording", rec)
    m = jc.IIDModel(jc.paper4(), 0.5)
    # one tile of 512 paths (the smallest program)
    kw = dict(paths=500, steps=3, seed=2, progress=False, estimator="plain", exact="off")
    r = jc.simulate(m, 1.0, [1.0, 0, 0, 0], kernel="recording", **kw)
    assert rec.calls >= 1
    assert r.metadata["kernel"] == "recording (test)"
    x = jc.simulate(m, 1.0, [1.0, 0, 0, 0], kernel="xla", **kw)
    np.testing.assert_array_equal(r.mean_X2, x.mean_X2)  # it left the tiles to the scan
    assert x.metadata["kernel_status"] is None
    # auto: the first registered kernel that covers the run and is available
    monkeypatch.setattr(plain, "TILE_KERNELS", {"xla": plain.TILE_KERNELS["xla"], "rec": rec})
    rec.name = "rec"
    assert plain.resolve_kernel("auto", m, jnp.float32, Threefry(20)) == "rec"
    rec.covers = False
    assert plain.resolve_kernel("auto", m, jnp.float32, Threefry(20)) == "xla"
    with pytest.raises(jc.InputError, match="kernel='rec' cannot run: it covers nothing"):
        plain.resolve_kernel("rec", m, jnp.float32, Threefry(20))


# ------------------------------------------------------------------- statistics from Python
def test_monomials_follow_binary_powering():
    """`power` multiplies in the order of binary powering, lowest bit first: the order the
    kernel follows, so both give the same bits."""
    v = np.float64(1.1)
    assert plain.power(v, 1) == v
    assert plain.power(v, 4) == (v * v) * (v * v)
    assert plain.power(v, 3) == v * (v * v)
    assert plain.power(v, 6) == (v * v) * ((v * v) * (v * v))
    assert plain.monomial((v, 2.0, 3.0), (2, 0, 1)) == (v * v) * 3.0
    with pytest.raises(ValueError, match="positive exponent"):
        plain.monomial((v, v, v), (0, 0, 0))


def test_every_device_column_is_defined_from_the_primitives():
    assert {c for c, _ in plain.DEVICE_COLUMNS} <= set(plain.MONOMIALS)
    assert plain.PRIMITIVES == _native.KERNEL_PRIMITIVES
    est = PlainEstimator(
        model=jc.IIDModel(jc.paper4(), 0.5), x0=jnp.zeros(4), step_sizes=jnp.ones(3),
        x_init="fixed", dtype=jnp.float32, eps=0.0,
    )  # fmt: skip
    leaves, cols, top = _native.statistics_plan(est)
    assert top == -1 and len(cols) == 2 * len(plain.DEVICE_COLUMNS)
    exps = [tuple(leaves[i : i + 3]) for i in range(0, len(leaves), 3)]
    assert len(set(exps)) == len(exps)  # each distinct monomial once
    for (name, op), (leaf, code) in zip(plain.DEVICE_COLUMNS, np.reshape(cols, (-1, 2)),
                                        strict=True):  # fmt: skip
        assert exps[leaf] == plain.MONOMIALS[name] and code == ("max" == op)


class _MoreStatistics(PlainEstimator):
    """The plain estimator with three more columns, defined in `MONOMIALS` only."""

    def columns(self):
        return super().columns() + (
            Column("sum_X3", "sum"),
            Column("sum_Xd2", "sum"),
            Column("max_X4", "max"),
        )


EXTRA = {"sum_X3": (3, 0, 0), "sum_Xd2": (1, 0, 1), "max_X4": (4, 0, 0)}


@needs_native
@pytest.mark.parametrize(
    "dtype", [jnp.float32, pytest.param(jnp.float64, marks=pytest.mark.float64)]
)
def test_a_statistic_added_in_python_runs_in_the_kernel(monkeypatch, dtype):
    """New columns (a third power, a product of two primitives, a maximum of a fourth power)
    need one entry each in `MONOMIALS`: the native kernel's blocks then agree with the XLA
    program's to rounding, its eight usual columns are the same bits as without the new ones,
    and at step 0 (every path starts at `x0`) they are the closed forms."""
    for k, v in EXTRA.items():
        monkeypatch.setitem(plain.MONOMIALS, k, v)
    model = jc.MarkovModel(jc.paper4(), 0.6, 0.9)
    x0 = np.array([5.0, 2.0, 1.0, 1.0])
    kw = dict(model=model, x0=jnp.asarray(x0, dtype), step_sizes=jnp.full(12, 0.9, dtype),
              x_init="fixed", dtype=dtype, eps=1e-6)  # fmt: skip
    t, real = 1024, 1000
    key = jnp.asarray([3, 9], jnp.uint32)

    def run(*ests):  # one program for all of them
        def go(first):
            idx = first + jnp.arange(t, dtype=jnp.uint32)
            ctx = TileContext(key, idx, idx < jnp.uint32(real), Xoshiro128pp())
            return [tile_run(est, ctx) for est in ests]

        return [np.asarray(o) for o in jax.jit(go)(jnp.uint32(0))]

    with jax.enable_x64(True):
        nat, xla, usual = run(
            _MoreStatistics(kernel="native", **kw),
            _MoreStatistics(kernel="xla", **kw),
            PlainEstimator(kernel="native", **kw),
        )
    assert nat.shape == (11, 13, 2)
    np.testing.assert_array_equal(nat[:8], usual)
    tol = 1e-11 if dtype == jnp.float64 else 2e-5
    for c in range(1, 11):
        np.testing.assert_allclose(nat[c], xla[c], rtol=tol, atol=tol * np.abs(xla[c]).max())
    big = x0.max() - x0.min()
    d2 = np.sum((x0 - x0.mean()) ** 2)
    per_block = np.array([512, real - 512])
    np.testing.assert_allclose(nat[8, 0], per_block * big**3, rtol=1e-12)
    np.testing.assert_allclose(nat[9, 0], per_block * big * d2, rtol=1e-12)
    np.testing.assert_allclose(nat[10, 0], big**4, rtol=1e-12)


class _Permuted(PlainEstimator):
    """The usual columns in reverse order with a product of two primitives (a leaf the kernel
    stores) among them: a plan whose columns of each primitive still match the kernel's
    compiled signatures (fused passes), the product left to the chunks."""

    def columns(self):
        cols = PlainEstimator.columns(self)
        usual, top = cols[: len(plain.DEVICE_COLUMNS)][::-1], cols[len(plain.DEVICE_COLUMNS) :]
        return usual[:3] + (Column("sum_Xd2", "sum"),) + usual[3:] + top


@needs_native
@pytest.mark.parametrize(
    "dtype", [jnp.float32, pytest.param(jnp.float64, marks=pytest.mark.float64)]
)
@pytest.mark.parametrize("markov", [False, True])
def test_fused_passes_give_the_bits_of_the_chunks(monkeypatch, dtype, markov):
    """The kernel reduces the columns of one primitive in one pass where their (power, op)
    pairs match a compiled signature, whatever their order among the columns, and every other
    column by chunks of one op and power: both are the same trees on the same leaves, so a
    plan run with and without the fused passes gives the same bits, and the permuted plan the
    usual plan's columns."""
    monkeypatch.setitem(plain.MONOMIALS, "sum_Xd2", (1, 0, 1))
    model = jc.MarkovModel(jc.paper4(), 0.6, 0.9) if markov else jc.IIDModel(jc.cycle(5), 0.6)
    n = model.graph.n
    kw = dict(model=model, x0=jnp.linspace(-1.0, 3.0, n, dtype=dtype),
              step_sizes=jnp.full(9, 0.45, dtype), x_init="normal", dtype=dtype, eps=0.3,
              tail=(8, 0, 0))  # fmt: skip
    permuted = _Permuted(kernel="native", **kw)
    usual = PlainEstimator(kernel="native", **kw)
    assert _native.fused_columns(usual) == len(plain.DEVICE_COLUMNS)
    assert _native.fused_columns(permuted) == len(plain.DEVICE_COLUMNS)  # not sum_Xd2
    assert _native.fused_columns(permuted, fuse=False) == 0
    more = _MoreStatistics(kernel="native", **kw)
    for k, v in EXTRA.items():
        monkeypatch.setitem(plain.MONOMIALS, k, v)
    assert _native.fused_columns(more) == 4  # the count word's and ||d||^2's; X has 6 columns
    t = 1536
    key = jnp.asarray([5, 1], jnp.uint32)

    def run(*plans):  # one program for all of them
        def go(first):
            idx = first + jnp.arange(t, dtype=jnp.uint32)
            ctx = TileContext(key, idx, idx < jnp.uint32(t - 77), Xoshiro128pp())
            return [_native.plain_blocks(est, ctx, fuse=fuse) for est, fuse in plans]

        return [[np.asarray(a) for a in out] for out in jax.jit(go)(jnp.uint32(11))]

    with jax.enable_x64(True):
        (fused, fused_top), (chunks, chunks_top), (ref, ref_top) = run(
            (permuted, True), (permuted, False), (usual, True)
        )
    assert np.isfinite(fused).all() and fused.shape == (9, 10, 3)
    np.testing.assert_array_equal(fused, chunks)
    np.testing.assert_array_equal(fused_top, chunks_top)
    np.testing.assert_array_equal(fused_top, ref_top)
    names = [c.name for c in permuted.columns() if c.op != "top"]
    usual_names = [name for name, _ in plain.DEVICE_COLUMNS]
    for j, name in enumerate(names):
        if name != "sum_Xd2":
            np.testing.assert_array_equal(fused[j], ref[usual_names.index(name)])


def test_a_column_without_a_monomial_is_refused_before_the_kernel_runs():
    class Unknown(PlainEstimator):
        def columns(self):
            return super().columns() + (Column("mystery", "sum"),)

    est = Unknown(
        model=jc.IIDModel(jc.paper4(), 0.5), x0=jnp.zeros(4), step_sizes=jnp.ones(3),
        x_init="fixed", dtype=jnp.float32, eps=0.0,
    )  # fmt: skip
    with pytest.raises(ValueError, match="'mystery' has no monomial"):
        _native.statistics_plan(est)


# -------------------------------------------------------------------------- native_status
def test_native_status_is_a_structured_record():
    s = jc.native_status()
    assert isinstance(s, _native.NativeStatus)
    d = s.to_dict()
    assert {"available", "variant", "reason", "compiled", "runnable", "compiler"} <= set(d)
    assert json.loads(json.dumps(d)) == d
    with pytest.raises(AttributeError):
        s.available = not s.available  # frozen
    if s.available:
        assert str(s) == f"native ({s.variant})" and s.variant in s.runnable
        assert set(s.runnable) <= set(s.compiled) and "generic" in s.compiled
        assert (s.reason is None) == (s.variant in _native.AUTO_ISAS)
    else:
        assert s.variant is None and str(s) == s.reason


@pytest.fixture(scope="module")
def statuses_in_subprocess(tmp_path_factory) -> dict:
    """`native_status()` of a fresh process started with `JAXCONS_NATIVE=0` (`"disabled"`), and
    then, the variable unset, of a library that is missing with the reason of a failed build
    next to it (`"failed"`): one process for both."""
    tmp = tmp_path_factory.mktemp("status")
    (tmp / "BUILD_FAILED.txt").write_text("no C++ compiler found (set CXX)\n")
    code = (
        "import json, os, pathlib, jaxcons, jaxcons._native as n;"
        "disabled = jaxcons.native_status().to_dict();"
        "del os.environ['JAXCONS_NATIVE'];"
        f"n._LIBRARY = pathlib.Path({str(tmp / 'missing.so')!r});"
        f"n._FAILURE = pathlib.Path({str(tmp / 'BUILD_FAILED.txt')!r});"
        "n._loaded.cache_clear();"
        "print(json.dumps({'disabled': disabled, 'failed': jaxcons.native_status().to_dict()}))"
    )
    env = dict(os.environ, JAXCONS_NATIVE="0")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_native_status_says_why_not(statuses_in_subprocess):
    d = statuses_in_subprocess["disabled"]
    assert d["available"] is False and d["variant"] is None
    assert d["reason"] == "disabled by JAXCONS_NATIVE=0"


def test_a_failed_build_leaves_its_reason_for_native_status(statuses_in_subprocess):
    """Without the library, the reason recorded by the failed build is the status's reason."""
    d = statuses_in_subprocess["failed"]
    assert d["available"] is False
    assert "was not built" in d["reason"] and "no C++ compiler found (set CXX)" in d["reason"]


def test_the_auto_reason_names_a_compiler_without_the_wider_targets():
    why = _native.auto_reason("generic", ("generic",), "gcc 9.4", x86=True)
    assert "avx512 and avx2" in why and "x86-64-v4/x86-64-v3" in why and "gcc 9.4" in why
    assert "kernel='auto' does not take" in why
    why = _native.auto_reason("generic", ("generic", "avx2", "avx512"), "gcc 12", x86=True)
    assert "built without" not in why and "kernel='auto' does not take" in why
    assert _native.auto_reason("avx2", ("generic", "avx2"), "gcc 12", x86=True) is None


@needs_native
def test_the_metadata_records_the_status():
    m = jc.IIDModel(jc.paper4(), 0.5)
    r = jc.simulate(m, 1.0, [1.0, 0, 0, 0], paths=600, steps=2, progress=False,
                    kernel="native", estimator="plain")  # fmt: skip
    assert r.metadata["kernel"] == str(jc.native_status())
    assert r.metadata["kernel_status"] == jc.native_status().to_dict()


# ------------------------------------------------------------------------------ jaxcons info
def test_info_command(capsys):
    from jaxcons._cli import main

    assert main(["info", "--json", "-"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["jax"] == jax.__version__ and rec["numpy"] == np.__version__
    assert rec["jaxlib"] and rec["jaxcons"] == jc.__version__
    assert rec["device_count"] == len(jax.devices()) >= 1
    assert rec["native"] == jc.native_status().to_dict()
    assert main(["info"]) == 0
    text = capsys.readouterr().out
    assert "native kernel:" in text and f"jax{' ' * 3}" in text.replace("jaxlib", "")
    assert "available" in text and "device_count" in text


# ------------------------------------------------------------------------------------ build
STUB = r"""
#include <cstdint>
#include "xla/ffi/api/c_api.h"
#define JAXCONS_CAT2(a, b) a##_##b
#define JAXCONS_CAT(a, b) JAXCONS_CAT2(a, b)
extern "C" __attribute__((visibility("default"))) XLA_FFI_Error*
JAXCONS_CAT(jaxcons_plain_tile, JAXCONS_ARCH)(XLA_FFI_CallFrame*) { return nullptr; }
extern "C" __attribute__((visibility("default"))) uint32_t
JAXCONS_CAT(jaxcons_native_probe, JAXCONS_ARCH)() { return PROBE; }
"""


def _stub(tmp_path, probe: str):
    from jaxcons._native import build

    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    (src / "plain.cc").write_text(STUB.replace("PROBE", probe))
    shutil.copyfile(build.HERE / "dispatch.cc", src / "dispatch.cc")
    return src


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
def test_the_build_flags_warn_and_the_dispatcher_is_clean(tmp_path):
    """-Wall -Wextra are on (no -w), and dispatch.cc compiles without a warning under them
    (plain.cc too: JAXCONS_SLOW=1, it takes minutes)."""
    from jaxcons._native import build

    assert "-Wall" in build.COMMON and "-Wextra" in build.COMMON and "-w" not in build.COMMON
    inc = build.ffi_include_dir()
    files = ["dispatch.cc"] + (["plain.cc"] if os.environ.get("JAXCONS_SLOW") == "1" else [])
    for f in files:
        cmd = [build.compiler(), *build.COMMON, "-Werror", "-DJAXCONS_HAVE_AVX2", f"-isystem{inc}"]
        cmd += ["-c", str(build.HERE / f), "-o", str(tmp_path / "x.o")]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr[-3000:]


@pytest.mark.skipif(not HAVE_COMPILER or not X86, reason="x86-64 with a C++ compiler")
def test_a_compiler_without_the_level_names_builds_the_variants_feature_by_feature(
    tmp_path, monkeypatch
):
    """A refused `-march=x86-64-v3` / `-v4` falls back to the same instruction sets spelt
    feature by feature; refused both ways, the variant is left out and the library says so."""
    from jaxcons._native import build

    refused = tuple(
        (n, ["-march=x86-64-v99"] if n != "generic" else f, vb) for n, f, vb in build.X86_VARIANTS
    )
    monkeypatch.setattr(build, "X86_VARIANTS", refused)
    src = _stub(tmp_path, f"{build.probe_value()}u")
    lib = ctypes.CDLL(str(build.build(tmp_path / "a", root=src)))
    lib.jaxcons_native_compiled.restype = ctypes.c_char_p
    assert lib.jaxcons_native_compiled().decode() == "generic,avx2,avx512"
    monkeypatch.setattr(build, "FALLBACK_FLAGS", {"avx2": ["-mno-such-set"],
                                                  "avx512": ["-mno-such-set"]})  # fmt: skip
    lib = ctypes.CDLL(str(build.build(tmp_path / "b", root=src)))
    lib.jaxcons_native_compiled.restype = ctypes.c_char_p
    assert lib.jaxcons_native_compiled().decode() == "generic"
    assert lib.jaxcons_native_runs(b"avx2") == 0 and lib.jaxcons_native_runs(b"generic") == 1


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
@pytest.mark.parametrize("probe", ["12345u", "(__builtin_trap(), 0u)"], ids=["wrong", "crash"])
def test_a_library_whose_variants_do_not_run_is_not_installed(tmp_path, probe):
    """Every variant this CPU is said to run is run once before the install: a variant that
    computes a wrong value or dies refuses the library, and nothing is installed."""
    from jaxcons._native import build

    src = _stub(tmp_path, probe)
    with pytest.raises(RuntimeError, match="it is not installed"):
        build.build(tmp_path / "out", root=src)
    assert not (tmp_path / "out" / build.LIBRARY).exists()
    assert build.probe_value() == _reference_probe()


def _reference_probe() -> int:
    """The probe's value from the engine's Threefry (not the build script's copy)."""
    from jaxcons._engine.rng import threefry2x32

    y0, y1 = threefry2x32(jnp.uint32(1), jnp.uint32(2), jnp.arange(16, dtype=jnp.uint32),
                          jnp.uint32(7))  # fmt: skip
    out = 0
    for a, b in zip(np.asarray(y0).tolist(), np.asarray(y1).tolist(), strict=True):
        out ^= a ^ b
    return out


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
def test_a_failed_build_is_recorded_and_announced(tmp_path, monkeypatch, capsys):
    """The build hook prints a framed message on stderr and leaves the reason where the loader
    finds it; with JAXCONS_BUILD_NATIVE=1 the failure is the install's."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("_hook_under_test", root / "hatch_build.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    build = hook._build_module()
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    monkeypatch.setattr(hook, "_build_module", lambda: build)

    class Hook(hook.CustomBuildHook):
        target_name = "wheel"

        def __init__(self):
            pass

    data = {"force_include": {}}
    monkeypatch.delenv("JAXCONS_BUILD_NATIVE", raising=False)
    h = Hook()
    h.initialize("standard", data)
    err = capsys.readouterr().err
    assert "native CPU kernel was NOT built" in err and "no C++ compiler found" in err
    ((failure, name),) = data["force_include"].items()
    assert name.endswith("_native/lib/BUILD_FAILED.txt")
    assert "no C++ compiler found" in Path(failure).read_text()
    h.finalize("standard", data, None)  # the wheel's temporary folder goes
    assert not Path(failure).exists()
    monkeypatch.setenv("JAXCONS_BUILD_NATIVE", "1")
    h = Hook()
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler"):
        h.initialize("standard", {"force_include": {}})
    h.finalize("standard", {}, None)
