"""The command-independent parts of mde's configs. Every command (train, prepare-kitti, evaluate,
study) describes its options as pydantic dataclasses; what does not depend on which command it
is lives here, in the bottom layer, so that a low layer (``kitti``'s prepare) uses it without
importing the training package.

- :mod:`mde.config.files`: reading a config file and a ``--set`` value, bounded against hostile input;
- :mod:`mde.config.overlay`: ``--set`` items and a command's flags as an overlay, and merging overlays;
- :mod:`mde.config.errors`: pydantic's errors as one ConfigError naming the key (did-you-mean);
- :mod:`mde.config.sections`: loading a config of named sections, and printing it;
- :mod:`mde.config.keys`: the docs' key tables, rendered from the schema.
"""
