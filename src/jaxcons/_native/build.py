"""Compile the native kernel library `jaxcons_native.so` (used by the package build hook).

`plain.cc` is compiled once per instruction set (on x86-64: baseline SSE2, AVX2 and AVX-512;
elsewhere: the compiler's default) and linked with `dispatch.cc`, which picks the widest set the
CPU runs. Only the XLA FFI headers that ship with `jaxlib` are needed (`jaxlib/include`), and a
C++17 compiler (`$CXX`, else `c++` or `g++`). The flags keep IEEE semantics: no fast-math and no
floating-point contraction, so the kernel's arithmetic is the XLA program's, bit for bit.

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
COMMON = ["-std=c++17", "-O3", "-fPIC", "-fvisibility=hidden", "-w"]
#: IEEE arithmetic as written: no contraction into FMAs (-ffp-contract=off), no fast-math;
#: -fno-math-errno only drops errno handling (no call here sets errno).
COMMON += ["-ffp-contract=off", "-fno-math-errno"]
#: (variant, flags, register bytes) on x86-64.
X86_VARIANTS = (
    ("generic", ["-march=x86-64"], 16),
    ("avx2", ["-march=x86-64-v3"], 32),
    ("avx512", ["-march=x86-64-v4", "-mprefer-vector-width=512"], 64),
)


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
    h.update(repr((shutil.which(cxx), version, COMMON, variants)).encode())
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


def compiler() -> str:
    for cand in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if cand and shutil.which(cand):
            return cand
    raise RuntimeError("no C++ compiler found (set CXX)")


def build(dest: Path, *, root: Path = HERE, verbose: bool = False, reuse: bool = True) -> Path:
    """Compile the library from the sources in `root` into the directory `dest` (written
    atomically, with its key file); returns its path. With `reuse`, a library with the same
    build key in `dest` is kept, or one in `root/lib` copied, instead of compiling."""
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
                return have if have == dest / LIBRARY else _install(have, dest, key)
    with tempfile.TemporaryDirectory() as tmp:

        def run(cmd):
            if verbose:
                print(" ".join(cmd), file=sys.stderr)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)}\n{proc.stdout}{proc.stderr}")

        def variant(spec):
            name, flags, vb = spec
            obj = Path(tmp) / f"plain_{name}.o"
            cmd = [cxx, *COMMON, *flags, f"-DJAXCONS_ARCH={name}", f"-DJAXCONS_VECTOR_BYTES={vb}"]
            try:
                run(cmd + [f"-I{inc}", "-c", str(root / "plain.cc"), "-o", str(obj)])
            except RuntimeError as exc:
                if name == "generic":
                    raise
                # a compiler without this instruction set: the library goes without the variant
                print(f"jaxcons: native variant {name} not built ({exc})", file=sys.stderr)
                return None
            return name, obj

        with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            built = [v for v in pool.map(variant, variants) if v is not None]
        disp = Path(tmp) / "dispatch.o"
        have = [f"-DJAXCONS_HAVE_{name.upper()}" for name, _ in built if name != "generic"]
        run(
            [cxx, *COMMON, *have, f'-DJAXCONS_SOURCE_HASH="{digest}"', f"-I{inc}", "-c"]
            + [str(root / "dispatch.cc"), "-o", str(disp)]
        )
        tmp_lib = Path(tmp) / LIBRARY
        run([cxx, "-shared", "-o", str(tmp_lib), *[str(o) for _, o in built], str(disp)])
        return _install(tmp_lib, dest, key)


if __name__ == "__main__":
    print(build(HERE / SUBDIR, verbose=True, reuse="--force" not in sys.argv[1:]))
