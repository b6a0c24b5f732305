"""experiments.bench.sampler: the result keeps every finished section when a run is cut short."""

from __future__ import annotations

import json

import pytest

from experiments.bench import sampler as bench_sampler
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.scene.files import atomic_write_text


@pytest.mark.slow  # ~30 s of compiling for a benchmark harness (make bench), not the planner
def test_partial_results_are_written_after_each_section(tmp_path):
    """`on_partial` sees the GADGET section, then each variant, before OMPL runs; the result names the
    CPU model, and the writer behind --out (`atomic_write_text`, creating the folder) leaves no
    temporary file behind."""
    seen = []
    g = GuideParams.create(lambda_cfg=0.0)
    res = bench_sampler.bench_sampler(
        num_problems=1, random_weights="tiny", num_steps=2, cbf_last_steps=1, cbf_iters=1, guide=g,
        full_warmup=False, ompl_time_limit=0.2,
        variants=(("two_steps", {"num_steps": 2, "cbf_last_steps": 0, "cbf_iters": 1}, g),),
        on_partial=lambda r: seen.append(json.loads(json.dumps(r))))
    assert [sorted(r["variants"]) for r in seen] == [[], ["two_steps"]]
    assert all(r["rrtconnect"] is None and r["gadget"]["latency_s"]["n"] == 1 for r in seen)
    assert res["rrtconnect"]["latency_s"]["n"] == 1 and res["variants"]["two_steps"]["latency_s"]["n"] == 1
    out = tmp_path / "device" / "b.json"
    atomic_write_text(out, json.dumps(res), make_parents=True)
    assert json.loads(out.read_text())["host"]["cpu"] and not list(out.parent.glob(".*tmp*"))
