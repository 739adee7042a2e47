"""Build hook: compile the native CPU kernel (`src/jaxcons/_native/build.py`) into the wheel.

Editable installs build the library next to its sources; regular wheels carry it as a
platform-specific file. Without a C++ compiler (or with `JAXCONS_BUILD_NATIVE=0`) the package
is built without it and runs everything on the XLA path, with a warning here.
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


def _build_module():
    spec = importlib.util.spec_from_file_location("_jaxcons_native_build", NATIVE / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class CustomBuildHook(BuildHookInterface):
    def initialize(self, version, build_data):
        if self.target_name != "wheel":
            return
        if os.environ.get("JAXCONS_BUILD_NATIVE", "").strip() == "0":
            return
        build = _build_module()
        try:
            if version == "editable":
                build.build(NATIVE / build.SUBDIR)
                return
            self._tmp = tempfile.TemporaryDirectory()
            lib = build.build(Path(self._tmp.name))
        except Exception as exc:  # noqa: BLE001 - a build without the kernel still works
            print(
                f"jaxcons: the native kernel was not built ({exc}); simulations will run on "
                "the XLA path",
                file=sys.stderr,
            )
            return
        build_data["force_include"][str(lib)] = f"jaxcons/_native/{build.SUBDIR}/{build.LIBRARY}"
        build_data["pure_python"] = False
        build_data["infer_tag"] = True

    def finalize(self, version, build_data, artifact_path):
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            tmp.cleanup()
