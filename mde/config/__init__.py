"""The command-independent parts of mde's configs: every command (train, prepare-kitti, evaluate,
study) describes its options as pydantic dataclasses, and what does not depend on which command
it is lives here, in the bottom layer, so that a low layer (``kitti``'s prepare) can use it
without importing the training package.

- :mod:`mde.config.keys`: the markdown key tables of the docs, rendered from the schema (each
  key's default and its ``Field(description=...)`` note), and the marked doc blocks they fill.
"""

from mde.config.keys import format_default, key_table, replace_block

__all__ = ["format_default", "key_table", "replace_block"]
