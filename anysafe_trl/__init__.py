"""anysafe_trl: TorchRL components for runtime-adaptable latent safety filters."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("anysafe-trl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"

__all__ = ["__version__"]
