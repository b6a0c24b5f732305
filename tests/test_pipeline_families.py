"""experiments.studies.pipeline_families: the per-family summary and the CLI's refusals (the runs are the study's)."""

from __future__ import annotations

from experiments.studies import pipeline_families as pf


def _rec(fam, i, planned, success=False, contact=False, reached=True):
    r = {"family": fam, "index": i, "status": "success" if planned else "no_valid_sample", "planned": planned,
         "scan_s": 1.0, "plan_s": 2.0 + i, "twin_voxels": 1000}
    if planned:
        r.update(executed=True, success=success, contact=contact, reached=reached, audit_free=not contact,
                 source="diffusion", tracking_error_max_rad=0.004, tcp_error_max_m=0.005, duration_s=3.0)
    return r


def test_summary_counts_planned_executed_and_failures():
    recs = [_rec("shelf", 0, True, success=True), _rec("shelf", 1, True, contact=True),
            _rec("shelf", 2, True, reached=False), _rec("shelf", 3, False), _rec("cage", 0, True, success=True)]
    s = pf.summarise(recs)
    assert list(s) == ["shelf", "cage"]  # FAMILIES order
    sh = s["shelf"]
    assert (sh["n"], sh["planned"], sh["executed_without_contact"], sh["contact"], sh["not_reached"]) == (4, 3, 1, 1, 1)
    assert sh["audit_free"] == 2 and sh["statuses"] == {"no_valid_sample": 1, "success": 3}
    assert sh["plan_s_p50"] == 3.5
    text = pf.table(s)
    assert "| shelf | 4 | 3 (75 %) | 0 / 0 / 1 | 1 (25 %) | 1 / 1 |" in text
    assert "| cage | 1 | 1 (100 %) | 0 / 0 / 0 | 1 (100 %) |" in text


def test_cli_refuses_an_unknown_family(capsys):
    assert pf.main(["--families", "shelf,nope", "--n", "1", "--out", "/tmp/unused"]) == 2
    assert "nope" in capsys.readouterr().err
