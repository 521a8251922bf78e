"""Scoring depth against GT: the pure core that training's validation and ``mde evaluate`` share.

Below the model and training in the layers (numpy, the on-disk format and the native crop boxes
only), so validation scores with the same code evaluation does without importing ``mde.eval``.

Modules: :mod:`~mde.scoring.crops` (the protocols' crop boxes), :mod:`~mde.scoring.metrics`
(per-image pixel sums, the Eigen metrics), :mod:`~mde.scoring.resize` (bilinear resize to the GT
grid), :mod:`~mde.scoring.score` (the per-image scorer, :func:`~mde.scoring.score.score_frames`),
:mod:`~mde.scoring.testset` (reading a prepared test split's rows and GT variants) and
:mod:`~mde.scoring.stereo_depth` (a disparity model's depth: stereo baselines, ``fx·B/d``).
``mde.eval`` re-exports the names users call.
"""
