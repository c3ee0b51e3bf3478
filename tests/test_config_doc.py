"""docs/config.md is the configuration reference generated from the pydantic models, and it is current."""

from __future__ import annotations

from vsplan.config import ExperimentConfig
from vsplan.config_doc import DOC_PATH, field_comments, render
from vsplan.sweep.sweep_config import SweepConfig


def test_docs_config_md_is_current():
    assert DOC_PATH.read_text() == render(), "run: python -m vsplan.config_doc --write"


def _sections(model):
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(sub, type) and hasattr(sub, "model_fields") and not hasattr(sub, "sample"):
            yield f"{name}", sub
            for inner, subsub in _sections(sub):
                yield f"{name}.{inner}", subsub


def test_every_key_is_documented():
    text = render()
    for model in (ExperimentConfig, SweepConfig):
        for where, sub in [("", model), *_sections(model)]:
            comments = field_comments(sub)
            for key, field in sub.model_fields.items():
                is_table = isinstance(field.annotation, type) and hasattr(field.annotation, "model_fields")
                if is_table and not hasattr(field.annotation, "sample"):
                    continue
                assert comments.get(key), f"{model.__name__} {where}.{key} has no #: comment"
                assert f"| `{key}` |" in text
