"""The study presets (``mde study --config NAME``): partial study specs in the file format that
mde.study.spec reads and validates (its module docstring), kept apart from the format itself."""

from __future__ import annotations

from typing import Any

__all__ = ["STUDY_PRESETS", "CPU_WORLD", "HYBRID_WORLD"]

# The demo's world (mde.loop.demo): 2 labeled drives (16 left-camera frames with GT), 1 val,
# 10 unlabeled (100 frames, 1 : 6.25), 4 unseen test drives.
CPU_WORLD: dict[str, Any] = {"drives": 17, "frames": 10, "labeled_drives": 2, "val_drives": 1,
                             "image_size": [64, 128], "seed": 0, "sides": ["l"]}

STUDY_PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's comparison (Tables 4.10-4.12) at full size, for a GPU: a plain chain and a
    # noisy chain of 2 students each, and the equal-budget noisy teacher. Needs --data.
    "thesis-study": {
        "base": "thesis",
        "generations": 2,
        "variants": {
            "plain": {"set": {"iterate": {"teacher_noise": False}}},
            "noisy": {},
            "noisy-equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        },
        "rows": {"plain/gen0": "Teacher", "plain/gen1": "Student-1 (plain chain)",
                 "plain/gen2": "Student-2 (plain chain)", "noisy/gen0": "Noisy-Teacher",
                 "noisy/gen1": "Student-1", "noisy/gen2": "Student-2",
                 "noisy-equal-budget/gen0": "Noisy-Teacher (equal budget)"},
    },
    # The same comparison at a size that fits a 2-core CPU (issue 12): B0 at 64×128 on a
    # synthetic world laid out as the thesis's data (1 : 6 labeled : unlabeled frames).
    "cpu-study": {
        "base": "cpu-study",
        "generations": 2,
        "data": {"world": CPU_WORLD},
        "variants": {
            "plain": {"generations": 0, "set": {"iterate": {"teacher_noise": False}}},
            "noisy": {},
            "noisy-equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        },
        "rows": {"plain/gen0": "Teacher", "noisy/gen0": "Noisy-Teacher", "noisy/gen1": "Student-1",
                 "noisy/gen2": "Student-2", "noisy-equal-budget/gen0": "Noisy-Teacher (equal budget)"},
    },
    # The levers of issue 13 against the thesis's setting, one student generation each: every
    # lever is a student overlay, so all variants share one teacher per seed.
    "cpu-levers": {
        "base": "cpu-study",
        "generations": 1,
        "data": {"world": CPU_WORLD},
        "variants": {
            "thesis": {},
            "image-balance": {"set": {"iterate": {"student": {"loss": {"balance": "image"}}}}},
            "gt-rows": {"set": {"iterate": {"student": {"loss": {"pseudo_coverage": "gt_rows"}}}}},
            "separate-batches": {"set": {"iterate": {"student": {
                "data": {"unlabeled_ratio": 3}, "loss": {"balance": "source", "pseudo_weight": 1.0}}}}},
            "strong-noise": {"set": {"iterate": {"student": {"data": {"augment": "student-strong"}}}}},
            # Confidence (item 1): the teacher's labels carry a per-pixel confidence; the student
            # keeps the most confident 80 % of each label (Cho et al.) or weights pixels by it.
            "conf-keep": {"set": {"pseudo": {"confidence": "flip"},
                                  "iterate": {"student": {"loss": {"confidence": "keep", "confidence_keep": 0.8}}}}},
            "conf-weight": {"set": {"pseudo": {"confidence": "flip"},
                                    "iterate": {"student": {"loss": {"confidence": "weight"}}}}},
            "mc-keep": {"set": {"pseudo": {"confidence": "mc_dropout"},
                                "iterate": {"student": {"loss": {"confidence": "keep", "confidence_keep": 0.8}}}}},
            "equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
            # A converged teacher: the equal-budget teacher (shared with the variant above) labels
            # for a student, so the student learns from labels as good as the control's own
            # predictions. The thesis's teacher trained 50 epochs to convergence; at 32 steps the
            # CPU world's teacher is far from it, and its labels show it.
            "budget-teacher": {"set": {"iterate": {"teacher_budget": "student"}}},
            "budget-teacher-plus": {"set": {"iterate": {"teacher_budget": "student", "student": {
                "loss": {"pseudo_coverage": "gt_rows", "balance": "image"}}}}},
        },
        "rows": {"thesis/gen0": "Noisy-Teacher", "thesis/gen1": "Student-1 (thesis)",
                 "image-balance/gen1": "Student-1 (per-image loss)", "gt-rows/gen1": "Student-1 (GT rows only)",
                 "separate-batches/gen1": "Student-1 (separate batches, r = 3)",
                 "strong-noise/gen1": "Student-1 (student-strong noise)",
                 "conf-keep/gen1": "Student-1 (flip confidence, keep 80 %)",
                 "conf-weight/gen1": "Student-1 (flip confidence, weighted)",
                 "mc-keep/gen1": "Student-1 (MC-dropout confidence, keep 80 %)",
                 "equal-budget/gen0": "Noisy-Teacher (equal budget)",
                 "budget-teacher/gen1": "Student-1 of the equal-budget teacher",
                 "budget-teacher-plus/gen1": "Student-1 of the equal-budget teacher (GT rows, per-image loss)"},
        "comparisons": [
            {"a": "thesis/gen1", "b": "thesis/gen0", "label": "Student-1 (thesis) − Noisy-Teacher"},
            {"a": "thesis/gen1", "b": "equal-budget/gen0", "label": "Student-1 (thesis) − equal-budget teacher"},
            {"a": "image-balance/gen1", "b": "thesis/gen1", "label": "per-image loss − thesis"},
            {"a": "gt-rows/gen1", "b": "thesis/gen1", "label": "GT rows only − thesis"},
            {"a": "separate-batches/gen1", "b": "thesis/gen1", "label": "separate batches − thesis"},
            {"a": "strong-noise/gen1", "b": "thesis/gen1", "label": "student-strong noise − thesis"},
            {"a": "conf-keep/gen1", "b": "thesis/gen1", "label": "flip confidence, keep 80 % − thesis"},
            {"a": "conf-weight/gen1", "b": "thesis/gen1", "label": "flip confidence, weighted − thesis"},
            {"a": "mc-keep/gen1", "b": "thesis/gen1", "label": "MC-dropout confidence, keep 80 % − thesis"},
            {"a": "image-balance/gen1", "b": "equal-budget/gen0", "label": "per-image loss − equal-budget teacher"},
            {"a": "separate-batches/gen1", "b": "equal-budget/gen0",
             "label": "separate batches − equal-budget teacher"},
            {"a": "budget-teacher/gen1", "b": "equal-budget/gen0",
             "label": "Student-1 of the equal-budget teacher − that teacher"},
            {"a": "budget-teacher-plus/gen1", "b": "equal-budget/gen0",
             "label": "Student-1 of the equal-budget teacher (GT rows, per-image) − that teacher"},
            {"a": "budget-teacher-plus/gen1", "b": "budget-teacher/gen1",
             "label": "GT rows + per-image loss, from the equal-budget teacher"},
        ],
    },
}


# Issue 21: stereo-hybrid teachers and students against every equal-budget control, on a world
# with both cameras (the stereo terms need the right view; the lidar models see both cameras'
# rows too, as on KITTI). Under the thesis's budget rule a pair objective draws a frame's two
# rows as one sample, so a hybrid teacher (labeled + unlabeled frames) and its students take
# 232 steps, the lidar student 464 and the lidar teacher 64: every student is compared with a
# control of its own step count (the `-eb` variants), and the hybrid teacher is its students'
# equal-budget control by construction.
HYBRID_WORLD: dict[str, Any] = {**CPU_WORLD, "sides": ["l", "r"]}
_HYB = {"train": {"objective": "hybrid"}}


def _hybrid_study(world: dict[str, Any], levers: bool) -> dict[str, Any]:
    variants: dict[str, Any] = {
        "lidar": {},
        "lidar-eb": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        "hybrid": {"set": _HYB},
        # the single-model controls: a hybrid model with the lidar student's steps, and a lidar
        # teacher with a hybrid student's steps (teacher_budget reads the student overlay's budget)
        "hybrid-single": {"generations": 0, "set": {**_HYB, "iterate": {
            "teacher_budget": "student", "student": {"train": {"objective": "supervised"}}}}},
        "lidar-eb-hybrid": {"generations": 0, "set": {"iterate": {
            "teacher_budget": "student", "student": _HYB}}},
    }
    rows = {"lidar/gen0": "Noisy-Teacher (lidar)", "lidar/gen1": "Student-1 (lidar)",
            "lidar-eb/gen0": "Noisy-Teacher (lidar, Student-1's steps)",
            "hybrid/gen0": "Noisy-Teacher (hybrid)", "hybrid/gen1": "Student-1 (hybrid)",
            "hybrid-single/gen0": "Hybrid single model (lidar Student-1's steps)",
            "lidar-eb-hybrid/gen0": "Noisy-Teacher (lidar, hybrid Student-1's steps)"}
    comps = [("lidar/gen1", "lidar/gen0"), ("lidar/gen1", "lidar-eb/gen0"), ("lidar/gen1", "hybrid-single/gen0"),
             ("hybrid/gen0", "lidar/gen0"), ("hybrid/gen1", "hybrid/gen0"), ("hybrid/gen1", "lidar-eb-hybrid/gen0"),
             ("hybrid-single/gen0", "lidar-eb/gen0")]
    if levers:
        variants.update({
            "hybrid-drop": {"set": {**_HYB, "iterate": {"student": {"loss": {"pseudo_drop_top": 0.1}}}}},
            "hybrid-cutmix": {"set": {**_HYB, "iterate": {"student": {
                "data": {"augment": {"preset": "monodepth", "cutmix": True}}}}}},
            "hybrid-sep": {"set": {**_HYB, "iterate": {"student": {
                "data": {"unlabeled_ratio": 3}, "loss": {"balance": "source"}}}}},
        })
        rows.update({"hybrid-drop/gen1": "Student-1 (hybrid, drop top 10 % loss)",
                     "hybrid-cutmix/gen1": "Student-1 (hybrid, CutMix)",
                     "hybrid-sep/gen1": "Student-1 (hybrid, separate batches r = 3, weight 3)"})
        for v in ("hybrid-drop", "hybrid-cutmix", "hybrid-sep"):
            comps += [(f"{v}/gen1", "hybrid/gen0"), (f"{v}/gen1", "lidar-eb-hybrid/gen0"),
                      (f"{v}/gen1", "hybrid/gen1")]
    return {"base": "cpu-study", "generations": 1, "data": {"world": world}, "variants": variants, "rows": rows,
            "comparisons": [{"a": a, "b": b, "label": f"{rows[a]} − {rows[b]}"} for a, b in comps]}


STUDY_PRESETS["cpu-hybrid"] = _hybrid_study(HYBRID_WORLD, levers=True)
STUDY_PRESETS["cpu-hybrid-frame"] = _hybrid_study({**HYBRID_WORLD, "partition": "frame"}, levers=False)


def _weights_probe() -> dict[str, Any]:
    """The one-seed probe that chose loss.photometric_weight's default: hybrid teachers at
    photometric weights 1-100 (and 4 photometric scales, and 3× the steps at weight 5), each with a
    one-epoch student, which exists only so that the study pseudo-labels the unlabeled frames and
    scores the teacher's labels by row band against the exact depth."""
    def variant(weight: float, scales: int = 1, long: bool = False) -> dict[str, Any]:
        s: dict[str, Any] = {"train": {"objective": "hybrid"}, "loss": {"photometric_weight": weight},
                             "iterate": {"student": {"train": {"epochs": 1}}}}
        if scales > 1:
            s["loss"]["photometric_scales"] = scales
        if long:  # 24 epochs, the lr schedule stretched 3× (the crude probe's 672 steps, about)
            s["train"]["epochs"] = 24
            s["optim"] = {"lr_decay_start": 15, "lr_decay_every": 3}
        return {"set": s}

    variants = {"w1": variant(1), "w5": variant(5), "w20": variant(20), "w50": variant(50), "w100": variant(100),
                "w20-s4": variant(20, scales=4), "w50-s4": variant(50, scales=4), "w5-long": variant(5, long=True)}
    rows = {f"{v}/gen0": f"Noisy-Teacher (hybrid, {v})" for v in variants}
    rows.update({f"{v}/gen1": f"Student-1 (hybrid, {v}, 1 epoch: labels only)" for v in variants})
    return {"base": "cpu-study", "generations": 1, "data": {"world": HYBRID_WORLD}, "variants": variants,
            "rows": rows, "comparisons": [{"a": f"{v}/gen0", "b": "w1/gen0", "label": f"{rows[v + '/gen0']} − weight 1"}
                                          for v in variants if v != "w1"]}


STUDY_PRESETS["cpu-hybrid-weights"] = _weights_probe()
