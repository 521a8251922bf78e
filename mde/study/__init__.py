"""Seeded studies over ``iterate`` configurations (``mde study``): variants × seeds with shared
models, paired differences with intervals, and the report."""

from mde.study.spec import STUDY_PRESETS, StudySpec, load_study

__all__ = ["STUDY_PRESETS", "StudySpec", "load_study"]
