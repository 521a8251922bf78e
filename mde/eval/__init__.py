"""Evaluation: KITTI Eigen protocols, metrics, tables, predictions and figures (SPEC §3).

Cheap to import (numpy only); torch, pyarrow, matplotlib and the native module load when first needed.

Main entry points::

    from mde.eval import evaluate, load_predictor, open_predictions, build_tables, format_markdown
    pred = load_predictor("runs/x/student-1.safetensors")
    res = evaluate(pred, "data/prepared", protocols=["garg", "eigen"])
    print(format_markdown(build_tables([res])))
"""

from mde.eval.evaluate import EvalResult, evaluate, evaluate_gt_variants
from mde.eval.predictions import key_to_filename, key_to_stem, open_predictions
from mde.eval.tables import MetricsTable, build_tables, format_csv, format_markdown, tables_to_json
from mde.predictor import Predictor, load_predictor
from mde.scoring.crops import PROTOCOLS, Box, eigen_box, garg_box, kb_crop_box, kb_garg_box, protocol_box
from mde.scoring.metrics import METRIC_NAMES, TABLE_METRICS, compute_metrics
from mde.scoring.score import ProtocolResult, score_frames
from mde.scoring.testset import TestSetInfo, gt_variant_splits, iter_test_rows, read_test_info

__all__ = [
    "PROTOCOLS", "Box", "garg_box", "eigen_box", "kb_crop_box", "kb_garg_box", "protocol_box",
    "TestSetInfo", "gt_variant_splits", "iter_test_rows", "read_test_info",
    "EvalResult", "ProtocolResult", "evaluate", "evaluate_gt_variants", "score_frames",
    "METRIC_NAMES", "TABLE_METRICS", "compute_metrics",
    "key_to_filename", "key_to_stem", "open_predictions",
    "Predictor", "load_predictor",
    "MetricsTable", "build_tables", "format_csv", "format_markdown", "tables_to_json",
]
