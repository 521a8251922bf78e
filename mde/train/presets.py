"""Named training configs, usable wherever a config file is accepted (``--config tiny``):
partial configs merged over the defaults (the thesis's) by mde.train.config.load_config."""

from __future__ import annotations

from typing import Any

__all__ = ["PRESETS"]

# Named configs usable wherever a config file is accepted (``--config tiny``).
PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's main pipeline (Table 4.12, lower half): B7, noisy teacher, 2 noisy students.
    "thesis": {},
    # Table 4.12, upper half: the plain teacher ("without injecting any noise").
    "thesis-plain-teacher": {"iterate": {"teacher_noise": False}},
    # The thesis with the one issue-13 lever that the 3-seed CPU study found to matter
    # (docs/results/cpu-levers.md): a converged teacher. The teacher trains as many steps as
    # Student-1 takes (on the labeled frames only), so its labels are as good as the equal-budget
    # control's own predictions; the student then trails that control by +0.003 to +0.011
    # AbsRel (on the annotated GT an interval that excludes 0) instead of by 0.09-0.12. The loss, coverage, batch and confidence
    # levers changed AbsRel by less than the seed spread and are left at the thesis's values.
    "thesis-plus": {"iterate": {"teacher_budget": "student"}},
    # The demo presets: B0 at low resolution, a few hundred CPU steps in all. The schedule keeps
    # the thesis's shape (constant, then halved) compressed into the short run. One torch thread:
    # on a busy 2-core machine two OpenMP threads wait on each other (measured 0.3 s/step with
    # one thread vs 0.7-15 s with two at load 2.5; 0.21 s with two on an idle machine).
    "tiny": {
        "model": {"name": "effnet-b0-wasp"},
        "data": {"input_size": [64, 128], "val_limit": 16, "threads": 1},
        "optim": {"lr": 1e-3, "lr_decay_start": 10, "lr_decay_every": 3},
        "train": {"epochs": 14, "batch_size": 4, "steps_per_epoch": 8, "log_every": 4, "threads": 1},
        "pseudo": {"batch_size": 16, "shard_rows": 64},
        "iterate": {"student": {"train": {"epochs": 12, "steps_per_epoch": 10},
                                "optim": {"lr_decay_start": 8, "lr_decay_every": 3}}},
    },
    # The demo (issue 12): B0 at 64×128 on a world laid out as the thesis's data (1 : 6), every
    # model the same epochs over its own set (the thesis's budget rule: a student takes ~7× the
    # teacher's steps). The /32 feature map is 2×4, where every dilation above 1 reaches into the
    # zero padding, so the WASP cascade uses rate 1 throughout. 8 epochs with the CPU study's
    # schedule (10 before issue 24: the demo took 395-423 s on an idle 2-core machine, 80 % of it
    # training). A step is compute-bound (a student epoch: 11 s at batch 4 and at batch 8), and a
    # second torch thread saved 10-15 % idle but lost 8× to any other process on the cores.
    "demo": {
        "model": {"name": "effnet-b0-wasp", "wasp_rates": [1, 1, 1]},
        "data": {"input_size": [64, 128], "val_limit": 16, "threads": 1},
        "optim": {"lr": 1e-3, "lr_decay_start": 5, "lr_decay_every": 1},
        "train": {"epochs": 8, "batch_size": 4, "log_every": 8, "threads": 1},
        "pseudo": {"batch_size": 16, "shard_rows": 64},
    },

    "small": {
        "model": {"name": "effnet-b0-wasp"},
        "data": {"input_size": [128, 256], "val_limit": 32},
        "optim": {"lr": 5e-4, "lr_decay_start": 20, "lr_decay_every": 5},
        "train": {"epochs": 30, "batch_size": 4, "steps_per_epoch": 16, "log_every": 8},
        "pseudo": {"batch_size": 16, "shard_rows": 128},
        "iterate": {"student": {"train": {"epochs": 30, "steps_per_epoch": 24}}},
    },
}

# Thesis Table 4.5 (issue 14): Modified Monodepth, trained self-supervised on stereo pairs with
# Monodepth's loss and augmentation. Monodepth's schedule is the thesis's defaults already (Adam
# 1e-4, halved after epochs 30 and 40, 50 epochs; batch 4, the thesis's choice over Monodepth's
# 8), at 256×512 from the prepared size; no pretrained weights. "Eff." is the EfficientNet-B7
# encoder with Monodepth's decoder, "Eff.&ASPP" the same encoder with mde's WASP decoder.
PRESETS["modified-monodepth"] = {"model": {"name": "monodepth-effnet-b7"}, "train": {"objective": "stereo"}}
PRESETS["modified-monodepth-aspp"] = {"model": {"name": "monodepth-effnet-b7-wasp"}, "train": {"objective": "stereo"}}

# The CPU study (``mde study --config cpu-study``): the demo's model and data settings; 8 epochs
# (lr halved from epoch 5 on, every epoch) so 3 seeds fit ~45 min on 2 cores.
PRESETS["cpu-study"] = {
    **PRESETS["demo"],
    "optim": {"lr": 1e-3, "lr_decay_start": 5, "lr_decay_every": 1},
    "train": {"epochs": 8, "batch_size": 4, "log_every": 16, "threads": 1},
}

# Issue 21: the thesis (B7, noisy teacher, 2 noisy students, its schedule) with every generation
# trained on the hybrid objective: SILog on lidar GT / pseudo-labels plus 20 × the stereo
# photometric term (its default) and the smoothness term of the depth over the whole frame, the
# unlabeled frames feeding the teacher's stereo terms (prepare both cameras). The students leave
# out each pseudo-labelled image's 10 % largest-loss pixels: on the CPU world (5 seeds,
# docs/results/cpu-hybrid.md) that student is the one lever that beats its teacher on AbsRel and
# RMSE on both GTs, at no cost per step. Separate batches (r = 3) gave a lower AbsRel but 4× the
# samples per step, unmeasured at B7 on a GPU; CutMix did nothing measurable. On the thesis's
# frame partition (prepare-kitti's default) a lidar teacher of the hybrid student's steps was
# better on the lidar rows (+0.017 AbsRel) and far worse over the full frame (same doc).
PRESETS["thesis-hybrid"] = {"train": {"objective": "hybrid"},
                            "iterate": {"student": {"loss": {"pseudo_drop_top": 0.1}}}}
