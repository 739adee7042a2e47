"""Build hook: compile the native CPU kernel (`src/jaxcons/_native/build.py`) into the wheel.

Editable installs build the library next to its sources; regular wheels carry it as a
platform-specific file. Without a C++ compiler (or with `JAXCONS_BUILD_NATIVE=0`) the package
is built without it and runs everything on the XLA path. A failed build is reported on stderr
in a framed message (pip shows a build hook's output only with `-v`, or when the build fails,
so the package also carries the reason: `jaxcons.native_status().reason`, `jaxcons info`);
with `JAXCONS_BUILD_NATIVE=1` a failed build fails the install instead.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface

ROOT = Path(__file__).resolve().parent
NATIVE = ROOT / "src" / "jaxcons" / "_native"
SWITCH = "JAXCONS_BUILD_NATIVE"


def _build_module():
    spec = importlib.util.spec_from_file_location("_jaxcons_native_build", NATIVE / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _announce(reason: str) -> None:
    """The failure, framed, on stderr: the one place a build hook can say it."""
    bar = "=" * 78
    print(
        f"\n{bar}\njaxcons: the native CPU kernel was NOT built; simulations will run on the "
        f"XLA path (slower for small graphs).\nReason: {reason.strip()}\n"
        f"(`jaxcons info` reports this reason; set {SWITCH}=1 to make it an install error.)"
        f"\n{bar}\n",
        file=sys.stderr,
        flush=True,
    )


class CustomBuildHook(BuildHookInterface):
    def initialize(self, version, build_data):
        if self.target_name != "wheel":
            return
        switch = os.environ.get(SWITCH, "").strip()
        if switch not in ("", "0", "1"):
            raise ValueError(f"{SWITCH}={switch!r}: use 0 (build without the kernel) or 1")
        if switch == "0":
            return
        build = _build_module()
        editable = version == "editable"
        if editable:
            dest = NATIVE / build.SUBDIR
        else:
            self._tmp = tempfile.TemporaryDirectory()
            dest = Path(self._tmp.name)
        try:
            lib = build.build(dest)
        except Exception as exc:  # noqa: BLE001 - a build without the kernel still works
            if switch == "1":
                raise
            reason = " ".join(str(exc).split())[:2000]
            failure = build.record_failure(dest, reason)
            _announce(reason)
            if not editable:  # the wheel carries the reason for the loader
                name = f"jaxcons/_native/{build.SUBDIR}/{build.FAILURE_FILE}"
                build_data["force_include"][str(failure)] = name
            return
        if editable:
            return
        build_data["force_include"][str(lib)] = f"jaxcons/_native/{build.SUBDIR}/{build.LIBRARY}"
        build_data["pure_python"] = False
        build_data["infer_tag"] = True

    def finalize(self, version, build_data, artifact_path):
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            tmp.cleanup()
