"""The installed package's version (from its metadata; `0+unknown` in an uninstalled tree)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jaxcons")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without installation
    __version__ = "0+unknown"
