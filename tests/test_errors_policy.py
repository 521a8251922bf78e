"""mde raises its own error classes (mde.errors) wherever a user's input can fail, so the CLI exits
with a code and one line instead of a traceback. A bare ``raise ValueError``/``raise TypeError`` in
mde/ is allowed only where it is reviewed below: each entry is (path, enclosing function, class) →
(how many such raises it holds, why it may stay). A new bare raise, or one more in a listed
function, fails this test until it is an mde error or is reviewed here."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Why a bare raise may stay, by kind; each entry adds the one line of its own.
PYDANTIC = "in a pydantic validator, which reports it as a ConfigError naming the key"
WRAPPED = "its caller catches it and raises an mde error naming the file"
GUARDED = "the config schema/checks or the CLI's choices refuse a user's value first"
INTERNAL = "an internal invariant: mde's own code supplies the value"
API = "a Python caller's argument contract: no file, flag or config key reaches it"

ALLOWED: dict[tuple[str, str, str], tuple[int, str]] = {
    # data
    ("mde/data/augment.py", "resolve", "ValueError"): (1, f"{API}; config names are checked by Config.validate"),
    ("mde/data/augment.py", "resolve", "TypeError"): (1, f"{API}; the config field is str | dict"),
    ("mde/data/augment.py", "canonical", "TypeError"): (1, f"{API}; the config field is str | dict"),
    ("mde/data/augment.py", "canonical", "ValueError"): (1, f"{PYDANTIC} (DataSection.augment)"),
    ("mde/data/loader.py", "_sources", "ValueError"): (1, f"{API}: training always passes its splits"),
    ("mde/data/loader.py", "_normalize", "ValueError"): (2, f"{API}: training passes 'imagenet'"),
    ("mde/data/loader.py", "_as_numpy", "TypeError"): (1, f"{API}: buffers are the loader's own arrays"),
    ("mde/data/loader.py", "ShardLoader.__init__", "ValueError"): (4, f"{GUARDED} (train.batch_size, data.prefetch)"),
    ("mde/data/loader.py", "ShardLoader.set_epoch", "ValueError"): (1, f"{INTERNAL} (the trainer's epoch)"),
    ("mde/data/loader.py", "ShardLoader.iter", "ValueError"): (1, f"{INTERNAL} (the trainer's resume batch)"),
    ("mde/data/loader.py", "ShardLoader.load_state_dict", "ValueError"): (1, f"{API}: mde never calls it"),
    ("mde/data/loader.py", "EpochIterator.__init__", "ValueError"): (1, f"{INTERNAL} (the loader's buffers)"),
    ("mde/data/synth.py", "write_split", "ValueError"): (1, f"{API}: a test and demo fixture writer"),
    ("mde/data/synth.py", "write_pseudo_split", "ValueError"): (1, f"{API}: a test and demo fixture writer"),
    # eval
    ("mde/eval/config.py", "EvaluateConfig._stereo", "ValueError"): (2, f"{PYDANTIC} (evaluate.stereo_protocols)"),
    ("mde/eval/evaluate.py", "evaluate", "TypeError"): (1, f"{API}: the CLI passes a predictor or predictions"),
    ("mde/eval/pointcloud.py", "points", "ValueError"): (1, f"{INTERNAL}: predict resizes depth to the image"),
    ("mde/eval/stereo2015.py", "find_stereo2015_frames", "ValueError"): (1, f"{INTERNAL}: gt comes from the protocol"),
    ("mde/eval/stereo2015.py", "score_monodepth_frames", "ValueError"): (1, f"{API}: the stereo objective passes 'disparity'"),
    ("mde/eval/stereo2015.py", "_prediction_kind", "ValueError"): (1, f"{INTERNAL}: the source's kind or the CLI's flag"),
    ("mde/eval/table45.py", "table_4_5", "ValueError"): (1, f"{GUARDED}: --table45 needs --stereo-protocol monodepth"),
    ("mde/eval/tables.py", "build_tables", "ValueError"): (1, f"{INTERNAL}: the CLI passes macro/micro"),
    ("mde/eval/visualize.py", "error_map", "ValueError"): (1, f"{GUARDED}: --error-kind has choices"),
    ("mde/eval/visualize.py", "_same", "ValueError"): (1, f"{INTERNAL}: panels are resized to the image"),
    # format
    ("mde/format/checkpoint.py", "_split", "TypeError"): (1, f"{INTERNAL}: writing mde's own model state"),
    ("mde/format/checkpoint.py", "_join", "ValueError"): (3, f"{WRAPPED} (read_checkpoint)"),
    ("mde/format/checkpoint_meta.py", "_input_size", "ValueError"): (1, f"{PYDANTIC} (input_size of a checkpoint)"),
    # config types and the prepare commands
    ("mde/config/types.py", "_size", "ValueError"): (1, f"{PYDANTIC} (prepare.image_size, prepare_folder.image_size)"),
    ("mde/config/types.py", "_ratio", "ValueError"): (1, f"{PYDANTIC} (prepare.labeled_ratio, prepare_folder.labeled_ratio)"),
    # Called by the prepare_folder.*_sequences validator (a ConfigError naming the key) and by the
    # --*-sequences argparse type, which re-raises it as ArgumentTypeError (exit 2, names the flag).
    ("mde/folder/config.py", "parse_entries_text", "ValueError"): (2, f"{PYDANTIC} (prepare_folder.*_sequences)"),
    # model
    ("mde/model/config.py", "_check_rate", "ValueError"): (1, PYDANTIC),
    ("mde/model/config.py", "ModelConfig.__post_init__", "ValueError"): (1, PYDANTIC),
    ("mde/model/config.py", "ModelConfig._check_name", "ValueError"): (1, PYDANTIC),
    ("mde/model/config.py", "ModelConfig._check_values", "ValueError"): (3, PYDANTIC),
    ("mde/model/config.py", "from_known_keys", "ValueError"): (1, f"{WRAPPED} (model_from_checkpoint)"),
    ("mde/model/decoder.py", "DepthDecoder.__init__", "ValueError"): (2, f"{INTERNAL}: the encoder's levels, the config's choice"),
    ("mde/model/loss.py", "_match", "ValueError"): (1, f"{INTERNAL}: the trainer's batches"),
    ("mde/model/loss.py", "silog_loss", "ValueError"): (1, f"{GUARDED} (loss.form)"),
    ("mde/model/rates.py", "resolve_rates", "ValueError"): (2, f"{PYDANTIC} (model.wasp_rates)"),
    ("mde/model/registry.py", "list_models", "ValueError"): (1, API),
    ("mde/model/registry.py", "create", "TypeError"): (3, f"{API}: Python's own class for a bad keyword argument"),
    ("mde/model/stereo.py", "_parse", "ValueError"): (1, f"{PYDANTIC} (model.name)"),
    ("mde/model/stereo.py", "StereoModelConfig.__post_init__", "ValueError"): (1, PYDANTIC),
    ("mde/model/stereo.py", "MonodepthDecoder.__init__", "ValueError"): (1, f"{INTERNAL}: the encoder's levels"),
    ("mde/model/wasp.py", "make_activation", "ValueError"): (1, f"{GUARDED} (model.activation)"),
    ("mde/predictor.py", "Predictor._forward", "ValueError"): (1, f"{INTERNAL}: mde's own networks' output"),
    # scoring
    ("mde/scoring/crops.py", "_check_size", "ValueError"): (1, f"{INTERNAL}: the GT's own shape"),
    ("mde/scoring/crops.py", "protocol_box", "ValueError"): (1, f"{GUARDED}: --protocol choices, iterate.eval_protocols"),
    ("mde/scoring/metrics.py", "valid_mask", "ValueError"): (1, f"{INTERNAL}: masks built on the GT's grid"),
    ("mde/scoring/metrics.py", "PixelSums.metrics", "ValueError"): (1, f"{INTERNAL}: callers skip empty images"),
    ("mde/scoring/metrics.py", "image_pixel_sums", "ValueError"): (1, f"{INTERNAL}: predictions are resized to the GT"),
    ("mde/scoring/metrics.py", "MetricAccumulator.macro", "ValueError"): (1, f"{INTERNAL}: scorers raise InputError first"),
    ("mde/scoring/metrics.py", "mean_of", "ValueError"): (1, f"{INTERNAL}: called on scored rows"),
    ("mde/scoring/resize.py", "resize_bilinear", "ValueError"): (2, f"{INTERNAL}: mde's predictions and GT sizes"),
    ("mde/scoring/score.py", "expand_protocols", "ValueError"): (2, f"{GUARDED}: --protocol choices, iterate.eval_protocols"),
    # study
    ("mde/study/spec.py", "StudyFile._base", "ValueError"): (1, f"{PYDANTIC} (the study file's base)"),
    # stereo
    ("mde/stereo/augment.py", "apply_photometric", "ValueError"): (2, f"{INTERNAL}: the trainer's pair batches"),
    ("mde/stereo/augment.py", "photometric_pair", "ValueError"): (1, f"{INTERNAL}: the trainer's pair batches"),
    ("mde/stereo/augment.py", "random_flip_swap", "ValueError"): (1, f"{INTERNAL}: the trainer's pair batches"),
    ("mde/stereo/loss.py", "StereoLossConfig.__post_init__", "ValueError"): (4, f"{GUARDED} (the loss section)"),
    ("mde/stereo/loss.py", "sample_horizontal", "ValueError"): (2, f"{INTERNAL}: the loss's own tensors"),
    ("mde/stereo/loss.py", "split_disparities", "ValueError"): (1, f"{INTERNAL}: mde's disparity networks"),
    ("mde/stereo/loss.py", "stereo_loss", "ValueError"): (3, f"{INTERNAL}: the trainer's batches and network"),
    ("mde/stereo/photometric.py", "depth_photometric", "ValueError"): (3, f"{GUARDED} (shapes: the trainer's batches; "
                                                                        "scales: HybridObjective.setup)"),
    # study
    ("mde/study/runner.py", "run_study", "ValueError"): (1, f"{API}: the CLI sets no callbacks"),
    ("mde/study/stats.py", "t_quantile_975", "ValueError"): (1, f"{INTERNAL}: the report asks for df ≥ 1"),
    ("mde/study/stats.py", "summarize", "ValueError"): (1, f"{INTERNAL}: the report skips empty cells"),
    ("mde/study/stats.py", "paired_difference", "ValueError"): (2, f"{INTERNAL}: the report pairs shared seeds"),
    # train
    ("mde/train/config_sections.py", "ModelSection._check_name", "ValueError"): (2, f"{PYDANTIC} (model.name)"),
    ("mde/train/config_sections.py", "DataSection._canonical_augment", "ValueError"): (1, f"{PYDANTIC} (data.augment)"),
    ("mde/train/loop.py", "Trainer.__init__", "ValueError"): (1, f"{API}: TrainJob.resolved is built by budget.plan_run"),
    ("mde/train/objective.py", "confidence_mask", "ValueError"): (1, f"{INTERNAL}: batch_loss passes the mode"),
    ("mde/train/objective.py", "batch_loss", "ValueError"): (2, f"{GUARDED} (loss.balance; the loader reads confidence)"),
}


def bare_raises(root: Path = ROOT) -> dict[tuple[str, str, str], int]:
    """(path, enclosing function, class) → count of ``raise ValueError/TypeError`` in mde/."""
    found: dict[tuple[str, str, str], int] = {}
    for path in sorted((root / "mde").rglob("*.py")):
        rel = path.relative_to(root).as_posix()

        def visit(node: ast.AST, scope: tuple[str, ...]) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    visit(child, (*scope, child.name))
                    continue
                if isinstance(child, ast.Raise) and child.exc is not None:
                    exc = child.exc.func if isinstance(child.exc, ast.Call) else child.exc
                    if isinstance(exc, ast.Name) and exc.id in ("ValueError", "TypeError"):
                        key = (rel, ".".join(scope) or "<module>", exc.id)
                        found[key] = found.get(key, 0) + 1
                visit(child, scope)

        visit(ast.parse(path.read_text(encoding="utf-8")), ())
    return found


def test_no_unreviewed_bare_value_or_type_error():
    found = bare_raises()
    new = {k: n for k, n in found.items() if n > ALLOWED.get(k, (0, ""))[0]}
    assert not new, ("bare ValueError/TypeError raises a user's input may reach: raise an mde.errors class "
                     f"naming the file/key, or review them in ALLOWED: {new}")


def test_the_allow_list_has_no_stale_entries():
    found = bare_raises()
    stale = {k: v[0] for k, v in ALLOWED.items() if found.get(k, 0) != v[0]}
    assert not stale, f"ALLOWED lists raises that are no longer there (fix the counts): {stale}"


def test_every_entry_says_why():
    assert all(reason.strip() for _, reason in ALLOWED.values())


def test_the_walk_finds_a_planted_raise(tmp_path):
    pkg = tmp_path / "mde"
    pkg.mkdir()
    (pkg / "m.py").write_text("class C:\n    def f(self, x):\n        if x:\n            raise ValueError('bad')\n"
                              "        raise TypeError\n")
    assert bare_raises(tmp_path) == {("mde/m.py", "C.f", "ValueError"): 1, ("mde/m.py", "C.f", "TypeError"): 1}
