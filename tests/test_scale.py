"""The scale study's rule and inputs (`experiments.studies.scale`): the choice follows the rule fixed before the
runs, and a candidate never trains on voxels of another point count."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.studies import scale
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.data import DatasetError


def _row(sr: float | None, latency: float | None, complete: bool = True) -> dict:
    return {"complete": complete, "mean_sr": sr, "latency_p50_s": latency}


def test_the_rule_takes_the_fastest_candidate_within_a_point_of_the_best():
    rows = {"small_n1024": _row(0.900, 0.050), "medium_n1024": _row(0.908, 0.090), "small_n2048": _row(0.880, 0.040)}
    assert scale.choose(rows) == "small_n1024"  # 0.8 points below the best, and faster
    rows["medium_n1024"] = _row(0.915, 0.090)
    assert scale.choose(rows) == "medium_n1024"  # 1.5 points: the larger model buys more than the tolerance
    rows["small_n4096"] = _row(0.990, 0.030, complete=False)
    assert scale.choose(rows) == "medium_n1024"  # an incomplete candidate is not ranked
    rows["small_n4096"] = _row(0.907, 0.030)
    assert scale.choose(rows) == "small_n4096"
    assert scale.choose({"small_n1024": _row(None, None, complete=False)}) is None


def test_a_candidate_refuses_shards_of_another_point_count(tmp_path):
    (tmp_path / "d_n2048").mkdir()
    with pytest.raises(DatasetError, match="no shards"):
        scale.check_points(str(tmp_path / "d_n2048"), 2048)
    np.savez(tmp_path / "d_n2048" / "shard_00000.npz", voxels=np.zeros((2, 1024, 3), np.float32))
    with pytest.raises(DatasetError, match="1024 voxel points"):
        scale.check_points(scale.data_for(str(tmp_path / "d_n{n_max}"), 2048), 2048)
    scale.check_points(str(tmp_path / "d_n2048"), 1024)


def test_the_candidates_and_their_sizes():
    assert scale.CANDIDATES[scale.REFERENCE] == ("small", 1024)
    small, medium = scale.param_count_of("small", 1024), scale.param_count_of("medium", 1024)
    assert 1.2e6 < small < 1.4e6 and 4e6 < medium < 5e6  # the docstring's 1.3M and 4.5M
    assert scale.param_count_of("small", 4096) == small  # PointNet weights are shared over the points
    assert 4 * medium < 25 * 2**20  # the EMA weights fit a committed checkpoint (< 25 MB)


def test_bad_arguments_are_refused_before_any_work():
    with pytest.raises(ConfigurationError, match="unknown candidate"):
        scale.parse_args(["--candidates", "huge_n1024"])
    with pytest.raises(ConfigurationError, match="has no"):
        scale.parse_args(["--data", "/tmp/gen_data", "--candidates", "small_n1024,small_n2048"])
    assert scale.parse_args(["--data", "/tmp/gen_data", "--candidates", "small_n1024,medium_n1024"]).candidates
