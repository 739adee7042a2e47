"""The wheel: it builds offline, carries the license, `py.typed` and the console script, and
imports in a clean virtual environment (dependencies taken from this environment, never the
editable source tree)."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("hatchling")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (whl,) = out.glob("jaxcons-*.whl")
    return whl


def test_wheel_contents(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = zf.read(meta).decode()
        entry = zf.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt")))
    assert "jaxcons/py.typed" in names
    assert "jaxcons/__init__.py" in names and "jaxcons/_cli/__init__.py" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), sorted(names)[-10:]
    assert not any(n.startswith(("tests/", "docs/", "benchmarks/")) for n in names)
    assert "jaxcons = jaxcons._cli:main" in entry.decode()
    assert "License-Expression: Apache-2.0" in metadata or "License: Apache-2.0" in metadata
    assert "Project-URL: Source, https://github.com/jaxcons/jaxcons" in metadata
    assert "Classifier: Typing :: Typed" in metadata
    if any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        # the build hook compiled the native kernel into a platform wheel
        assert "jaxcons/_native/lib/jaxcons_native.so" in names
        assert not wheel.name.endswith("-none-any.whl"), wheel.name
        assert "jaxcons/_native/plain.cc" in names  # the sources it was built from


def test_wheel_imports_in_a_clean_venv(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    py = venv / "bin" / "python"
    purelib = Path(
        subprocess.run(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    # The wheel, unpacked as an installer would (pip is not in the bare venv).
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(purelib)
    # Dependencies from this environment's site-packages, but not its editable jaxcons.
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    deps |= set(site.getsitepackages())
    (purelib / "deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    code = (
        "import pathlib, sys, jaxcons\n"
        "f = pathlib.Path(jaxcons.__file__).resolve()\n"
        f"assert str(f).startswith({str(purelib.resolve())!r}), f\n"
        "assert (f.parent / 'py.typed').is_file()\n"
        "g = jaxcons.paper4(); m = jaxcons.IIDModel(g, 0.5)\n"
        "print(jaxcons.__version__, round(jaxcons.tau_dagger(m).tau, 6))\n"
        "from importlib.metadata import entry_points\n"
        "(ep,) = [e for e in entry_points(group='console_scripts') if e.name == 'jaxcons']\n"
        "assert ep.load().__module__ == 'jaxcons._cli'\n"
        "print(str(jaxcons.native_status()).replace(' ', '_'))\n"
    )
    proc = subprocess.run(
        [py, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    version, tau, native = proc.stdout.split()
    assert version == "0.1.0" and tau == "1.068858"
    if any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        assert native.startswith("native_("), native  # the wheel's kernel loads


def test_the_floors_file_pins_exactly_the_declared_floors():
    """`make test-floors` installs `.ci/floors.txt`; every runtime dependency's floor in
    pyproject.toml is pinned there at that version, so the floors that are claimed are the ones
    that are tested."""
    import tomllib
    from packaging.requirements import Requirement

    root = Path(__file__).resolve().parents[1]
    deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    floors = {}
    for d in deps:
        req = Requirement(d)
        low = [s.version for s in req.specifier if s.operator == ">="]
        assert len(low) == 1, f"{d}: every dependency has one floor"
        floors[req.name.lower()] = low[0]
    pins = {}
    for line in (root / ".ci" / "floors.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[name.strip().lower()] = version.strip()
    assert set(pins) == set(floors), set(pins) ^ set(floors)

    def release(v):
        return tuple(int(x) for x in v.split("."))

    for name, v in floors.items():
        got, want = release(pins[name]), release(v)
        same = got[: len(want)] == want and all(x == 0 for x in got[len(want) :])
        assert same, f"{name}: pinned {pins[name]} but the floor is {v}"
