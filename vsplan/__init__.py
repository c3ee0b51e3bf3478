"""vsplan: image-space path planning for robust visual servoing (Mezouar & Chaumette, ICRA 2000)."""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _distribution_version

try:
    __version__: str = _distribution_version("vsplan")  # one place: pyproject.toml's [project] version
except PackageNotFoundError:  # a source tree used without being installed
    __version__ = "0+unknown"
