"""mde: semi-supervised monocular depth estimation (KITTI data core in Rust, training in torch).

Importing ``mde`` is cheap: the native module, torch and timm are loaded only by the parts that
need them, so ``mde inspect`` and data-only users never pay for torch.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    # One source of truth: maturin stamps the workspace version (Cargo.toml) into the metadata.
    __version__ = version("mde")
except PackageNotFoundError:  # a source tree on sys.path, never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
