"""Shipping a trained model: ``mde export`` (checkpoint → ONNX with its preprocessing in the
model's metadata) and the onnxruntime predictor ``mde predict`` runs such a file with.

Modules: :mod:`~mde.deploy.deps` (the optional packages, as DependencyErrors naming their extra),
:mod:`~mde.deploy.metadata` (the ``mde.*`` metadata keys: written by export, read back by the
predictor), :mod:`~mde.deploy.preprocess` (the predictor's resize and normalisation in numpy),
:mod:`~mde.deploy.export` (torch → ONNX and the onnxruntime-vs-torch check),
:mod:`~mde.deploy.onnx_predictor`, :mod:`~mde.deploy.cli` (``mde export``).
"""
