"""``mde evaluate``: its flags and its run (config → sources → scores → tables).

Every flag is sugar for one key of the ``evaluate`` config (mde.eval.config): its default is None
("not given"), and the config is ``--config FILE`` ⊕ ``--set evaluate.KEY=VALUE`` ⊕ the flags given
(a flag wins over a ``--set`` of the same key), so a default is written once, in the config class,
and the checks across flags are the config's validators."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mde.errors import EXIT_OK
from mde.eval.cli.stereo_flags import add_stereo_calib
from mde.scoring.crops import PROTOCOL_DESCRIPTIONS, PROTOCOLS

__all__ = ["EVALUATE_DESCRIPTION", "FLAGS", "add_evaluate_arguments", "build_config", "run_evaluate"]

EVALUATE_DESCRIPTION = """\
Score checkpoints or precomputed predictions on a prepared test split (SPEC §3).

Per image, over GT pixels with 1e-3 < d* < cap inside the protocol's crop, after resizing the
prediction bilinearly to the GT's native size and clamping it to [1e-3, cap]; the table figure is
the mean over images. Frames without GT (e.g. the 45 Eigen frames without annotated GT) are
listed in the JSON and excluded, never scored as empty. Several --checkpoint/--predictions give
one row each, side by side in the layout of the thesis's Table 4.12.

GT variants: a dataset prepared with --annotated holds both test GTs, the improved GT in
<data>/test-annotated (652 Eigen frames) and raw LiDAR in <data>/test (697); both are scored, one
table per GT variant and protocol, each caption naming both (--gt picks one).

protocols:
""" + "\n".join(f"  {k:<8} {v}" for k, v in PROTOCOL_DESCRIPTIONS.items()) + """
  all      every protocol above

stereo protocols (--stereo2015, --stereo-protocol):
  monodepth  Table 4.5 as Monodepth scores it (default): disp_noc_0, F by image width, B = 0.54 m,
             every pixel with GT disparity > 0, full frame, plus D1-all
  noc, occ   disp_noc_0 / disp_occ_0 with the scoring above; needs --focal/--baseline or --stereo-calib

Every option is a key of the `evaluate` config: --config FILE (YAML/TOML/JSON with an `evaluate:`
section), --set evaluate.KEY=VALUE, and each flag sets one key (the flag wins over a --set of the
same key); --print-config prints the resolved config. Keys and defaults: docs/evaluation.md.

exit codes: 0 ok, 2 bad input (the message names the file), 3 missing input or optional dependency,
4 data differs from its manifest.
"""


# argparse dest → the config key it is sugar for (``sources``: --checkpoint and --predictions in
# command-line order, recorded by _AppendSource).
FLAGS = {dest: f"evaluate.{key}" for dest, key in {
    "sources": "sources", "name": "names", "train_data": "train_data", "data": "data", "split": "split", "gt": "gt",
    "protocol": "protocols", "median_scaling": "median_scaling", "flip": "flip", "max_depth": "max_depth",
    "min_depth": "min_depth", "micro": "micro", "limit": "limit", "stereo2015": "stereo2015",
    "stereo_protocol": "stereo_protocols", "focal": "focal", "baseline": "baseline", "stereo_calib": "stereo_calib",
    "stereo_crop": "stereo_crops", "disparity_predictions": "disparity_predictions", "table45": "table45",
    "json": "json", "csv": "csv", "markdown": "markdown", "per_image": "per_image", "plot_metrics": "plot_metrics",
    "quiet": "quiet", "progress": "progress", "device": "device", "batch_size": "batch_size"}.items()}


class _AppendSource(argparse.Action):
    """Record --checkpoint/--predictions in command-line order in ``args.sources``."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        items = list(getattr(namespace, self.dest) or [])
        items.append(values)
        setattr(namespace, self.dest, items)
        sources = list(getattr(namespace, "sources", None) or [])
        sources.append((self.dest, values))
        namespace.sources = sources


def _stereo_protocol(value: str) -> str:
    from mde.eval.stereo2015 import STEREO_PROTOCOLS

    if value in PROTOCOLS:
        raise argparse.ArgumentTypeError(
            f"{value!r} is a crop; crops of the stereo frames are --stereo-crop (the stereo "
            f"protocols are {', '.join(STEREO_PROTOCOLS)}, all)")
    if value not in STEREO_PROTOCOLS + ("all",):
        raise argparse.ArgumentTypeError(f"choose from {', '.join(STEREO_PROTOCOLS)}, all")
    return value


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``mde evaluate`` flags to ``parser`` (and return it)."""
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="YAML/TOML/JSON file with an `evaluate:` section of keys (flags override it)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="set a config key, e.g. --set evaluate.protocols=[garg,eigen] (repeatable)")
    parser.add_argument("--print-config", action="store_true", default=None,
                        help="print the resolved config as YAML, every key with its value (defaults included), and exit")
    src = parser.add_argument_group("what to score (repeat for a side-by-side table)")
    src.add_argument("--checkpoint", action=_AppendSource, metavar="CKPT", default=None,
                     help="a training checkpoint (checkpoint.safetensors); repeatable, one table row each, in order")
    src.add_argument("--predictions", action=_AppendSource, metavar="PATH", default=None,
                     help="precomputed depth in metres instead of a checkpoint: an .npz keyed by "
                          "test key, or a folder of 16-bit PNGs (depth*256) named by key with "
                          "'/' -> '__' and ' ' -> '_' plus '.png'; repeatable")
    src.add_argument("--name", action="append", default=None, metavar="LABEL",
                     help="row label for the N-th --checkpoint/--predictions (default: the "
                          "checkpoint's name, else Teacher/Student-g, else the file stem)")
    src.add_argument("--train-data", action="append", default=None, metavar="TEXT",
                     help="'train data' column for the N-th source (default from the checkpoint: "
                          "'GT' for generation 0, 'unl. + GT' for students)")
    data = parser.add_argument_group("test data and protocol")
    data.add_argument("--data", type=Path, metavar="DIR",
                      help="prepared dataset directory holding <split>/manifest.json and its "
                           "Arrow shards (from `mde prepare-kitti`); the GT variant is read from "
                           "the shard metadata (depth_source)")
    data.add_argument("--split",
                      help="split sub-directory of --data (default: test); its improved-GT copy "
                           "<split>-annotated is scored too when it exists")
    data.add_argument("--gt", choices=("all", "raw", "annotated"),
                      help="which test GT to score: all (default: every variant the dataset holds, "
                           "one table each), raw (LiDAR, <split>) or annotated (improved GT, "
                           "<split>-annotated, or <split> itself in a dataset prepared with only it)")
    data.add_argument("--protocol", action="append", choices=PROTOCOLS + ("all",), metavar="NAME",
                      help="crop protocol: garg (default; Garg box on the full frame), kb-garg "
                           "(KB crop, then Garg fractions), eigen, none, or all; repeatable")
    data.add_argument("--median-scaling", action="store_true", default=None,
                      help="scale each prediction by median(GT)/median(pred) before scoring; only "
                           "for relative-depth models (off by default, wrong for metric models)")
    data.add_argument("--flip", action="store_true", default=None,
                      help="flip post-processing: average with the mirrored image's prediction; for a "
                           "disparity model Monodepth's post-processing (the mirrored prediction at the left "
                           "border, the plain one at the right, their mean between); not part of the "
                           "reference protocol; stated in every table caption")
    data.add_argument("--max-depth", type=float, metavar="M",
                      help="depth cap in metres: GT must be < M, predictions clamped to M "
                           "(default: 80)")
    data.add_argument("--min-depth", type=float, metavar="M",
                      help="GT must be > M and predictions are clamped to at least M (default: 1e-3)")
    data.add_argument("--micro", action="store_true", default=None,
                      help="also print tables averaged over all pixels (micro, as iDisc) besides "
                           "the mean over images (macro)")
    data.add_argument("--limit", type=int, metavar="N",
                      help="score only the first N frames with GT (smoke tests; not a valid figure)")
    stereo = parser.add_argument_group("KITTI stereo 2015 (thesis Table 4.5)")
    stereo.add_argument("--stereo2015", type=Path, metavar="DIR",
                        help="KITTI 2015 'training' folder (image_2/, disp_noc_0/ and/or "
                             "disp_occ_0/): also score against depth = F*B/disparity; "
                             "--predictions are keyed by file stem (e.g. 000046_10)")
    stereo.add_argument("--stereo-protocol", action="append", type=_stereo_protocol, metavar="NAME",
                        help="monodepth (default; Table 4.5 as Monodepth scores it: disp_noc_0, F by "
                             "image width, B = 0.54 m, every GT pixel, full frame, plus D1-all), noc "
                             "(disp_noc_0) or occ (disp_occ_0) with mde's scoring and --focal/"
                             "--baseline or --stereo-calib, or all; repeatable, one table each")
    add_stereo_calib(stereo)
    stereo.add_argument("--stereo-crop", action="append", choices=PROTOCOLS + ("all",),
                        metavar="NAME", help="crop for the noc/occ protocols (default: none = full "
                                             "frame); repeatable")
    stereo.add_argument("--disparity-predictions", action="store_true", default=None,
                        help="the --predictions hold disparity as a fraction of the image width "
                             "(Monodepth's disparities), not depth; checkpoints of stereo models "
                             "say so themselves")
    stereo.add_argument("--table45", action="store_true", default=None,
                        help="print the monodepth-protocol table in the layout of thesis Table "
                             "4.5: the quoted Monodepth (VGG) row, then the rows scored here")
    out = parser.add_argument_group("output")
    out.add_argument("--json", type=Path, metavar="PATH",
                     help="write every table's figures plus per-model details (excluded keys, "
                          "micro averages, median ratios) as JSON")
    out.add_argument("--csv", type=Path, metavar="PATH",
                     help="write the tables as CSV (all metrics, full precision); '-' = stdout")
    out.add_argument("--markdown", type=Path, metavar="PATH",
                     help="write the markdown tables to PATH (they are printed to stdout anyway)")
    out.add_argument("--per-image", action="store_true", default=None,
                     help="include per-image metrics in the JSON")
    out.add_argument("--plot-metrics", type=Path, metavar="PNG",
                     help="plot the first table's metrics across its rows (generations)")
    out.add_argument("--quiet", action="store_true", default=None, help="print nothing to stdout")
    out.add_argument("--progress", action="store_true", default=None, help="show a progress bar")
    run = parser.add_argument_group("execution")
    run.add_argument("--device", help="torch device for checkpoints (default: cpu)")
    run.add_argument("--batch-size", type=int, metavar="N",
                     help="frames per forward pass (default: 4)")
    return parser


def build_config(args: argparse.Namespace):  # -> EvaluateConfig
    from mde.config.sections import load_cli_section
    from mde.eval.config import SECTION, EvaluateConfig

    values = dict(vars(args))
    if getattr(args, "sources", None):
        values["sources"] = [{kind: value} for kind, value in args.sources]
    return load_cli_section(EvaluateConfig, SECTION, args, FLAGS, values=values)



def _open_source(kind: str, value: str, cfg: Any) -> Any:
    if kind == "checkpoint":
        from mde.predictor import load_predictor

        return load_predictor(value, flip=cfg.flip, device=cfg.device)
    from mde.eval.predictions import open_predictions

    return open_predictions(value)  # --flip with predictions: refused by the config


def run_evaluate(args: argparse.Namespace) -> int:
    """Run ``mde evaluate``."""
    from mde.config.sections import dump_sections
    from mde.eval.config import SECTION
    from mde.eval.tables import build_tables, format_csv, format_markdown, write_outputs

    cfg = build_config(args)
    if getattr(args, "print_config", False):
        print(dump_sections({SECTION: cfg}), end="")
        return EXIT_OK
    from mde.eval.evaluate import evaluate_gt_variants

    protocols = cfg.expanded_protocols()
    averaging = cfg.averaging
    stereo_protocols = cfg.expanded_stereo_protocols()
    results = []
    stereo_results: dict[str, list[Any]] = {p: [] for p in stereo_protocols}
    for i, entry in enumerate(cfg.sources):
        kind = entry.kind
        source = _open_source(kind, entry.value, cfg)
        name = cfg.names[i] if i < len(cfg.names) else None
        tdata = cfg.train_data[i] if i < len(cfg.train_data) else None
        if cfg.data is not None:
            results += evaluate_gt_variants(
                source, cfg.data, split=cfg.split, gt=cfg.gt, protocols=protocols,
                median_scaling=cfg.median_scaling, min_depth=cfg.min_depth,
                max_depth=cfg.max_depth, batch_size=cfg.batch_size,
                keep_per_image=cfg.per_image, name=name, train_data=tdata,
                progress=cfg.progress, limit=cfg.limit, baseline=cfg.baseline,
            )
        if cfg.stereo2015 is not None:
            from mde.eval.stereo2015 import evaluate_stereo2015

            pkind = "disparity" if cfg.disparity_predictions and kind == "predictions" else None
            for sp in stereo_protocols:
                mono = sp == "monodepth"
                r = evaluate_stereo2015(
                    source, cfg.stereo2015, protocol=sp,
                    focal=None if mono else cfg.focal, baseline=None if mono else cfg.baseline,
                    calib=None if mono else cfg.stereo_calib,
                    protocols=("none",) if mono else cfg.expanded_stereo_crops(),
                    median_scaling=cfg.median_scaling, min_depth=cfg.min_depth,
                    max_depth=cfg.max_depth, keep_per_image=cfg.per_image, name=name,
                    prediction_kind=pkind,
                )
                if tdata is not None:
                    r.train_data = tdata
                stereo_results[sp].append(r)
    tables = build_tables(results, averaging)
    for sp, rs in stereo_results.items():
        if sp == "monodepth" and cfg.table45:
            from mde.eval.table45 import table_4_5

            tables.append(table_4_5(rs))  # the quoted rows are macro figures
            if "micro" in averaging:
                tables += build_tables(rs, ("micro",))
        else:
            tables += build_tables(rs, averaging)  # per protocol: noc and occ never share a table
    all_results = results + [r for rs in stereo_results.values() for r in rs]
    extra = {"command": "evaluate", "argv": sys.argv[1:]}
    csv_path = None if cfg.csv is None or str(cfg.csv) == "-" else cfg.csv
    write_outputs(tables, all_results, markdown=cfg.markdown, csv_path=csv_path,
                  json_path=cfg.json, extra=extra)
    if cfg.plot_metrics is not None and tables:
        from mde.eval.plots import plot_metrics_per_generation

        plot_metrics_per_generation(tables[0], cfg.plot_metrics)
    if not cfg.quiet:
        print(format_markdown(tables), end="")
        notes = []
        for r in all_results:
            if r.excluded_null:
                notes.append(f"{r.model} [{r.split}, GT {r.gt_variant}]: {len(r.excluded_null)} "
                             f"frame(s) without GT excluded (listed in --json)")
            for p in r.protocols.values():
                if p.excluded_empty:
                    notes.append(f"{r.model} [{r.split}, GT {r.gt_variant}, {p.protocol}]: "
                                 f"{len(p.excluded_empty)} frame(s) with no valid GT pixel in the "
                                 f"crop excluded")
        if notes:
            print("\n" + "\n".join(f"- {n}" for n in notes))
    if cfg.csv is not None and str(cfg.csv) == "-":
        print(format_csv(tables), end="")
    return EXIT_OK
