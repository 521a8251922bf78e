"""mde: semi-supervised monocular depth estimation (KITTI data core in Rust, training in torch).

Importing ``mde`` is cheap: the native module, torch and timm are loaded only by the parts that
need them, so ``mde inspect`` and data-only users never pay for torch.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
