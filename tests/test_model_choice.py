"""The model choice rule of experiments.studies.model_choice on synthetic records (no model is run)."""

from __future__ import annotations

import json

import pytest

from experiments.studies import model_choice as mc
from gadget_jax.errors import ConfigurationError

FAMS = ["spheres", "bin", "shelf", "tabletop", "cage"]


def _write(root, model, fam, successes, n=20):
    d = root / model / f"panda_{fam}"
    d.mkdir(parents=True, exist_ok=True)
    lines = [json.dumps({"index": i, "success": i < successes, "time_s": 1.0, "collision_intensity": 0.1,
                         "path_length": 3.0, "d_min": 0.02, "free_share": 0.5, "device": "cpu (cpu)"})
             for i in range(n)]
    (d / "gadget.jsonl").write_text("\n".join(lines) + "\n")


def test_highest_mean_sr_wins_unless_it_drops_a_paper_family(tmp_path):
    for f in FAMS:
        _write(tmp_path, "gadget_panda", f, 18)
        # better on the new families, 10 points worse on shelf: ineligible despite the higher mean
        _write(tmp_path, "gadget_mixed", f, 16 if f == "shelf" else 20)
        # better on the new families, 5 points worse on bin (at the tolerance): eligible
        _write(tmp_path, "gadget_panda_n2048", f, 17 if f == "bin" else 19)
    t = mc.summarize(tmp_path, ["gadget_panda", "gadget_mixed", "gadget_panda_n2048"], FAMS, 20)
    rank = {r["model"]: r for r in t["ranking"]}
    assert rank["gadget_mixed"]["mean_sr"] > rank["gadget_panda_n2048"]["mean_sr"] > rank["gadget_panda"]["mean_sr"]
    assert not rank["gadget_mixed"]["eligible"] and rank["gadget_panda_n2048"]["eligible"]
    assert t["choice"] == "gadget_panda_n2048"
    assert "pick at n = 20: **gadget_panda_n2048**" in mc.render(t)


def test_incomplete_candidates_are_not_chosen(tmp_path):
    for f in FAMS:
        _write(tmp_path, "gadget_panda", f, 15)
    _write(tmp_path, "gadget_mixed", "spheres", 20)  # one family only
    t = mc.summarize(tmp_path, ["gadget_panda", "gadget_mixed"], FAMS, 20)
    assert [r["model"] for r in t["ranking"]] == ["gadget_panda"] and t["choice"] == "gadget_panda"
    t = mc.summarize(tmp_path, ["gadget_panda"], FAMS, 25)  # fewer records than asked for: no choice
    assert t["choice"] is None
    t = mc.summarize(tmp_path, ["gadget_panda"], ["tabletop", "cage"], 20)  # no paper family among them
    assert t["choice"] == "gadget_panda" and t["ranking"][0]["worst_paper_delta"] == 0.0


def test_bad_arguments_are_typed_errors(tmp_path):
    with pytest.raises(ConfigurationError, match="unknown model or family"):
        mc.main(["--models", "nope", "--table-only", "--out", str(tmp_path)])
    with pytest.raises(ConfigurationError, match="--n must be >= 1"):
        mc.main(["--n", "0", "--table-only", "--out", str(tmp_path)])
