"""experiments.studies.pipeline refuses to summarise executions whose plan is gone."""

from __future__ import annotations

import json

import pytest

from gadget_jax.errors import GadgetError


def test_executions_without_their_plan_are_refused_not_replanned(tmp_path):
    from experiments.studies import pipeline

    (tmp_path / "executions.jsonl").write_text(json.dumps({"index": 0, "config_id": "x"}) + "\n")
    with pytest.raises(GadgetError, match="plan.npz is missing"):
        pipeline.main(["--out", str(tmp_path)])
    assert not (tmp_path / "plan.npz").exists()  # nothing was scanned or planned
