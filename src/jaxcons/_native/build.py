"""Compile the native kernel library `jaxcons_native.so` (used by the package build hook).

`plain.cc` is compiled once per instruction set (on x86-64: baseline SSE2, AVX2 and AVX-512;
elsewhere: the compiler's default) and linked with `dispatch.cc`, which picks the widest set the
CPU runs. Only the XLA FFI headers that ship with `jaxlib` are needed (`jaxlib/include`), and a
C++17 compiler (`$CXX`, else `c++` or `g++`). The flags keep IEEE semantics: no fast-math and no
floating-point contraction, so the kernel's arithmetic is the XLA program's, bit for bit. The
sources compile without warnings under `-Wall -Wextra` (the FFI headers are system headers).

A compiler without the `-march=x86-64-v3` / `-march=x86-64-v4` names (GCC before 11, Clang
before 12) builds the AVX2 / AVX-512 variants from the same instruction sets spelt feature by
feature (`FALLBACK_FLAGS`); a variant neither spelling builds is left out, and the library
records which variants it has (`jaxcons.native_status()` then says which are missing and why).

Before a library is installed, every variant this CPU is said to run is run once (`probe`, in a
child process, so that an instruction the CPU lacks cannot take the build down): a library none
of whose variants runs here, or whose dispatcher would pick a variant that does not, is refused.
A failed build leaves its reason in `lib/BUILD_FAILED.txt` (`record_failure`), which the loader
reports.

Run `python src/jaxcons/_native/build.py` to rebuild the library in place (`lib/`) after
editing the sources (`pip install -e .` does it too).

A build is skipped when an up-to-date library is at hand: each library is written with a
`.buildkey` file next to it, the digest of everything that determines the library's bytes (the
sources, this file, the compiler and its version, the FFI headers, the flags), and
`build` copies the library of `lib/` (or keeps the one in `dest`) when that key matches instead
of compiling again (a full build takes one to two minutes on a 2-core machine).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import importlib.util
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
LIBRARY = "jaxcons_native.so"
#: Where the library goes inside the package: a folder that is not a Python package, so that
#: module discovery (`pkgutil`) never takes the library for an extension module.
SUBDIR = "lib"
SOURCES = ("plain.cc", "dispatch.cc")
COMMON = ["-std=c++17", "-O3", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra"]
#: IEEE arithmetic as written: no contraction into FMAs (-ffp-contract=off), no fast-math;
#: -fno-math-errno only drops errno handling (no call here sets errno).
COMMON += ["-ffp-contract=off", "-fno-math-errno"]
#: (variant, flags, register bytes) on x86-64.
X86_VARIANTS = (
    ("generic", ["-march=x86-64"], 16),
    ("avx2", ["-march=x86-64-v3"], 32),
    ("avx512", ["-march=x86-64-v4", "-mprefer-vector-width=512"], 64),
)
_V3 = ["-march=x86-64", "-mavx2", "-mfma", "-mbmi", "-mbmi2", "-mlzcnt", "-mmovbe", "-mf16c"]
_V3 += ["-mpopcnt", "-msse4.2", "-mssse3", "-mcx16", "-msahf"]
#: The same instruction sets as `X86_VARIANTS`, feature by feature, for a compiler that does not
#: know the x86-64 level names (tried when the level name is refused).
FALLBACK_FLAGS = {
    "avx2": _V3,
    "avx512": _V3
    + ["-mavx512f", "-mavx512bw", "-mavx512cd", "-mavx512dq", "-mavx512vl"]
    + ["-mprefer-vector-width=512"],
}
#: What the x86-64 level names stand for (the messages of a library without a variant).
LEVELS = {"avx2": "x86-64-v3", "avx512": "x86-64-v4"}
#: Written next to the library's place when a build fails: the reason, for the loader.
FAILURE_FILE = "BUILD_FAILED.txt"


def source_hash(root: Path = HERE) -> str:
    """The SHA-256 (first 16 hex digits) of the kernel sources: the loader refuses a library
    built from other sources."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((root / name).read_bytes())
    return h.hexdigest()[:16]


def ffi_include_dir() -> Path:
    """`jaxlib/include` (the XLA FFI headers), found without importing jax."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("jaxlib is not installed: its XLA FFI headers are needed")
    inc = Path(next(iter(spec.submodule_search_locations))) / "include"
    if not (inc / "xla" / "ffi" / "api" / "ffi.h").exists():
        raise RuntimeError(f"no XLA FFI headers under {inc}")
    return inc


def build_key(cxx: str, inc: Path, variants, root: Path = HERE) -> str:
    """The digest of everything a library's bytes depend on (see the module docstring)."""
    h = hashlib.sha256(source_hash(root).encode())
    h.update(Path(__file__).read_bytes())
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    except OSError:
        version = ""
    h.update(repr((shutil.which(cxx), version, COMMON, variants, FALLBACK_FLAGS)).encode())
    # the headers' contents, not their location: pip builds in a fresh temporary environment
    # each time, whose jaxlib has the same headers under another path
    for f in sorted(p for p in inc.rglob("*") if p.is_file()):
        h.update(f.relative_to(inc).as_posix().encode() + b"\0" + f.read_bytes())
    h.update(platform.machine().encode())
    return h.hexdigest()


def _key_file(lib: Path) -> Path:
    return lib.with_name(lib.name + ".buildkey")


def _has_key(lib: Path, key: str) -> bool:
    try:
        return lib.is_file() and _key_file(lib).read_text().strip() == key
    except OSError:
        return False


def _install(src: Path, dest: Path, key: str) -> Path:
    """Copy the library `src` to `dest/LIBRARY` with its key file, each written atomically (the
    old key goes first: an interrupted install leaves a library without a key, never a library
    under another one's key)."""
    out = dest / LIBRARY
    part = dest / f".{LIBRARY}.{os.getpid()}.part"
    shutil.copyfile(src, part)
    _key_file(out).unlink(missing_ok=True)
    os.replace(part, out)
    kpart = dest / f".{LIBRARY}.{os.getpid()}.key.part"
    kpart.write_text(key + "\n")
    os.replace(kpart, _key_file(out))
    return out


def record_failure(dest: Path, reason: str) -> Path:
    """Write `reason` (why the library was not built) to `dest/FAILURE_FILE`, atomically."""
    dest.mkdir(parents=True, exist_ok=True)
    part = dest / f".{FAILURE_FILE}.{os.getpid()}.part"
    part.write_text(reason.strip() + "\n")
    os.replace(part, dest / FAILURE_FILE)
    return dest / FAILURE_FILE


def clear_failure(dest: Path) -> None:
    (dest / FAILURE_FILE).unlink(missing_ok=True)


def _compiler_name(cxx: str) -> str:
    """The first line of `cxx --version`, in characters safe inside a C string literal."""
    try:
        out = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    except OSError:
        out = ""
    line = (out.splitlines() or [cxx])[0]
    return "".join(ch for ch in line if ch.isalnum() or ch in " .,:;()+-_/")[:120]


def threefry_reference(k0: int, k1: int, x0: int, x1: int) -> tuple[int, int]:
    """Threefry-2x32-20 in plain Python (Random123; `jaxcons._engine.rng.threefry2x32`): the
    reference of `probe`, computed without importing the package."""
    m = 0xFFFFFFFF
    rot = (13, 15, 26, 6, 17, 29, 16, 24)
    ks = (k0, k1, k0 ^ k1 ^ 0x1BD11BDA)
    x0, x1 = (x0 + k0) & m, (x1 + k1) & m
    for r in range(20):
        x0 = (x0 + x1) & m
        s = rot[r % 8]
        x1 = ((x1 << s) | (x1 >> (32 - s))) & m
        x1 ^= x0
        if r % 4 == 3:
            j = (r + 1) // 4
            x0 = (x0 + ks[j % 3]) & m
            x1 = (x1 + ks[(j + 1) % 3] + j) & m
    return x0, x1


def probe_value() -> int:
    """What `jaxcons_native_probe_<variant>` returns (plain.cc: `probe`)."""
    out = 0
    for i in range(16):
        a, b = threefry_reference(1, 2, i, 7)
        out ^= a ^ b
    return out


_PROBE = """
import ctypes, sys
lib = ctypes.CDLL(sys.argv[1])
name = sys.argv[2]
if not lib.jaxcons_native_runs(name.encode()):
    print("skip")
else:
    f = getattr(lib, "jaxcons_native_probe_" + name)
    f.restype = ctypes.c_uint32
    print(f())
"""


def probe(lib: Path, variants) -> dict[str, str]:
    """Run each variant of the library `lib` once on this machine, each in a child process:
    `{variant: "ok" | "not run" (the CPU lacks it) | why it failed}`."""
    want = str(probe_value())
    out = {}
    for name in variants:
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE, str(lib), name],
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
        except (OSError, subprocess.TimeoutExpired) as exc:
            out[name] = f"could not be run ({exc})"
            continue
        got = proc.stdout.strip()
        if proc.returncode != 0:
            out[name] = f"crashed (exit status {proc.returncode}) {proc.stderr.strip()[-300:]}"
        elif got == "skip":
            out[name] = "not run"
        elif got != want:
            out[name] = f"computed {got}, not {want}"
        else:
            out[name] = "ok"
    return out


def check_runs(lib: Path, variants) -> list[str]:
    """The variants of `lib` that run here; `RuntimeError` if none does, or if one that this
    CPU is said to run (the dispatcher may pick it) does not compute the reference."""
    res = probe(lib, variants)
    bad = {v: r for v, r in res.items() if r not in ("ok", "not run")}
    if bad:
        raise RuntimeError(
            "the native library was built but its variant(s) "
            + "; ".join(f"{v} {r}" for v, r in bad.items())
            + " on this machine: it is not installed"
        )
    ok = [v for v, r in res.items() if r == "ok"]
    if not ok:
        raise RuntimeError(
            f"none of the native library's variants ({', '.join(variants)}) runs on this "
            "machine: it is not installed"
        )
    return ok


def compiler() -> str:
    for cand in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if cand and shutil.which(cand):
            return cand
    raise RuntimeError("no C++ compiler found (set CXX)")


def build(
    dest: Path, *, root: Path = HERE, verbose: bool = False, reuse: bool = True,
    check: bool = True,
) -> Path:  # fmt: skip
    """Compile the library from the sources in `root` into the directory `dest` (written
    atomically, with its key file); returns its path. With `reuse`, a library with the same
    build key in `dest` is kept, or one in `root/lib` copied, instead of compiling. With
    `check`, a new library is installed only if it runs here (`check_runs`). Errors are
    `RuntimeError`s saying why (the caller records them: `record_failure`)."""
    cxx = compiler()
    inc = ffi_include_dir()
    digest = source_hash(root)
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    variants = X86_VARIANTS if x86 else (("generic", [], 16),)
    dest.mkdir(parents=True, exist_ok=True)
    key = build_key(cxx, inc, variants, root)
    if reuse:
        for have in (dest / LIBRARY, root / SUBDIR / LIBRARY):
            if _has_key(have, key):
                if verbose:
                    print(f"up to date: {have}", file=sys.stderr)
                clear_failure(dest)
                return have if have == dest / LIBRARY else _install(have, dest, key)
    with tempfile.TemporaryDirectory() as tmp:

        def run(cmd):
            if verbose:
                print(" ".join(cmd), file=sys.stderr)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
            if proc.stderr.strip():  # warnings: the sources are meant to compile without any
                print(proc.stderr, file=sys.stderr, end="")

        def variant(spec):
            name, flags, vb = spec
            obj = Path(tmp) / f"plain_{name}.o"
            tries = [flags] + ([FALLBACK_FLAGS[name]] if x86 and name in FALLBACK_FLAGS else [])
            errors = []
            for fl in tries:
                cmd = [cxx, *COMMON, *fl, f"-DJAXCONS_ARCH={name}", f"-DJAXCONS_VECTOR_BYTES={vb}"]
                try:
                    run(cmd + [f"-isystem{inc}", "-c", str(root / "plain.cc"), "-o", str(obj)])
                    return name, obj
                except RuntimeError as exc:
                    if name == "generic":
                        raise
                    lines = [ln for ln in str(exc).splitlines() if "error" in ln.lower()]
                    errors.append((lines or str(exc).splitlines() or [""])[0][:200])
            # a compiler without this instruction set: the library goes without the variant
            print(
                f"jaxcons: native variant {name} not built: the compiler {cxx} refuses "
                f"{' '.join(flags)} ({errors[0]})",
                file=sys.stderr,
            )
            return None

        with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            built = [v for v in pool.map(variant, variants) if v is not None]
        disp = Path(tmp) / "dispatch.o"
        have = [f"-DJAXCONS_HAVE_{name.upper()}" for name, _ in built if name != "generic"]
        run(
            [cxx, *COMMON, *have, f'-DJAXCONS_SOURCE_HASH="{digest}"']
            + [f'-DJAXCONS_COMPILER="{_compiler_name(cxx)}"', f"-isystem{inc}", "-c"]
            + [str(root / "dispatch.cc"), "-o", str(disp)]
        )
        tmp_lib = Path(tmp) / LIBRARY
        run([cxx, "-shared", "-o", str(tmp_lib), *[str(o) for _, o in built], str(disp)])
        if check:
            check_runs(tmp_lib, [name for name, _ in built])
        out = _install(tmp_lib, dest, key)
        clear_failure(dest)
        return out


def main(argv: list[str]) -> int:
    """`python build.py [--force]`: rebuild `lib/` in place; a failure is recorded there and
    printed (exit status 1)."""
    dest = HERE / SUBDIR
    try:
        print(build(dest, verbose=True, reuse="--force" not in argv))
    except Exception as exc:  # noqa: BLE001 - any failure is reported the same way
        record_failure(dest, str(exc))
        print(f"jaxcons: the native kernel was not built: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
