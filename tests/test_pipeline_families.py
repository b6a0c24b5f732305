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


def test_a_grasp_query_scans_into_a_twin_with_its_target_marked(panda):
    """`scan_twin` with the study's default arguments (what `video --pipeline` plans with): the twin keeps the
    grasp target as target voxels, every one of them an obstacle voxel of the twin, near the target object."""
    import numpy as np

    from gadget_jax.perception.occupancy import TwinConfig
    from gadget_jax.scene.files import load_problems

    prob = next(p for p in load_problems("data/testsets/panda_tabletop.json.gz")[:5] if p.allowed_contacts)
    args = pf.parser().parse_args([])
    args.num_points = 64
    full, enc, rec = pf.scan_twin(panda, prob, 0, args, TwinConfig())
    target = np.asarray(full.target)
    assert rec["twin_voxels"] > 100 and 0 < rec["target_voxels"] == int(target.sum())
    assert not np.any(target & ~np.asarray(full.mask)) and enc.target is not None
    obj = next(o for o, n in zip(prob.scene.obstacles, prob.scene.obstacle_names(), strict=True)
               if n == prob.allowed_contacts[0][1])
    near = np.linalg.norm(np.asarray(full.points)[target] - np.asarray(obj.position), axis=1)
    assert near.max() < 0.2  # the object's voxels grown by the 2 cm margin, not the table's far side
    args.target = "exclude"
    assert pf.scan_twin(panda, prob, 0, args, TwinConfig())[0].target is None
