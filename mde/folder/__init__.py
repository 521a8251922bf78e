"""Generic dataset folders (``mde prepare-folder``; docs/datasets.md): layout reading
(:mod:`~mde.folder.layout`), ``calib.json`` (:mod:`~mde.folder.calib`), header checks
(:mod:`~mde.folder.checks`), split planning (:mod:`~mde.folder.plan`), the command
(:mod:`~mde.folder.prepare`, :mod:`~mde.folder.cli`) and the KITTI → folder rewrite
(:mod:`~mde.folder.from_kitti`)."""
