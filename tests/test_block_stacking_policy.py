"""The block-stacking policy report (`experiments.block_stacking_policy`): coverage counts on
hand-made targets, and the pipeline on a tiny random policy."""

import json

import numpy as np

from experiments import block_stacking_policy as bp
from envs.block_stacking.scene import CUBE_HALF


def _layout():
    # Cubes 0 and 1 on the table, 2 on top of 1, 3 on the table: clear cubes are 0, 2, 3.
    h = 2 * CUBE_HALF
    return np.array([[0.1, 0.0, CUBE_HALF], [-0.1, 0.0, CUBE_HALF], [-0.1, 0.0, CUBE_HALF + h],
                     [0.0, 0.1, CUBE_HALF]])


def test_coverage_counts_distinct_clear_covered_and_none():
    blocks = np.stack([_layout(), _layout()])
    target = np.array([[0, 0, 2, -1, 1], [3, 3, 3, 3, 3]])
    cov = bp.coverage(target, blocks)
    np.testing.assert_array_equal(cov["distinct"], [3, 1])
    np.testing.assert_array_equal(cov["clear"], [3, 3])
    np.testing.assert_array_equal(cov["covered"], [1, 0])   # cube 1 is under cube 2
    np.testing.assert_array_equal(cov["none"], [1, 0])


def test_layout_reliance_tells_reading_the_cubes_from_ignoring_them():
    rng = np.random.default_rng(0)
    blocks = np.concatenate([rng.uniform(-0.15, 0.15, (5, 4, 2)), np.full((5, 4, 1), 0.025)], -1)
    # A policy that closes on its own state's cubes, and one that closes at the same spots
    # whatever the layout.
    reads = np.zeros((5, 8, 6, 4))
    reads[..., 3:, 3] = 1.0
    reads[..., :3] = blocks[:, np.arange(8) % 4][:, :, None, :]
    ignores = reads.copy()
    ignores[..., :3] = blocks[0, np.arange(8) % 4][None, :, None, :]
    r = bp.layout_reliance(reads, blocks)
    assert r["own_median_m"] == 0.0 and r["own_within_radius"] == 1.0
    assert r["other_median_m"] > 0.01 and r["other_within_radius"] < 1.0
    i = bp.layout_reliance(ignores, blocks)
    # Ignoring the layout, a sample is as near its own cubes as another state's: only state 0's
    # samples are on their own cubes, and only state 4's on the next layout's (state 0's).
    assert i["own_within_radius"] == i["other_within_radius"] == 0.2
    assert bp.layout_reliance(reads[:1], blocks[:1]) is None


def test_failure_causes_split_every_sample_once_and_measure_the_close_offset():
    blocks = _layout()[None]
    # Four samples that close (grip 1 from step 3) at: cube 0's centre; 2 cm beside cube 3;
    # 5 mm above cube 2; nowhere near a cube.
    points = np.array([blocks[0, 0], blocks[0, 3] + [0.02, 0.0, 0.0], blocks[0, 2] + [0.0, 0.0, 0.005],
                       [0.3, 0.3, 0.1]])
    samples = np.zeros((1, 4, 6, 4))
    samples[..., :3] = points[None, :, None, :]
    samples[..., 3:, 3] = 1.0
    target = np.array([[0, 3, 2, -1]])
    held = np.array([[0, -1, 2, -1]])
    success = np.array([[True, False, False, False]])      # sample 2 held its cube but moved another
    c = bp.failure_causes(samples, blocks, target, held, success)
    assert c["success"] == 0.25 and c["no_cube"] == 0.25 and c["grasp_missed"] == 0.25
    assert c["disturbed"] == 0.25 and c["held_other"] == 0.0
    assert abs(sum(c[k] for k in ("success", "no_cube", "grasp_missed", "held_other", "disturbed")) - 1) < 1e-12
    np.testing.assert_allclose([c["xy_median_m"], c["z_median_m"]], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c["xy_p90_m"], 0.016, atol=1e-9)     # of 0, 0.02, 0: the 90th percentile
    assert abs(c["close_within_tol"] - 2 / 3) < 1e-12 and c["missed_within_tol"] == 0.0
    none = bp.failure_causes(samples, blocks, np.full((1, 4), -1), np.full((1, 4), -1), np.zeros((1, 4), bool))
    assert none["no_cube"] == 1.0 and none["xy_median_m"] is None and none["missed_within_tol"] is None


def test_report_end_to_end_tiny(tmp_path):
    out = tmp_path / "pol"
    report = bp.main(["--tiny", "--n-states", "3", "--batch", "4", "--out", str(out)])
    r = report["results"]
    assert report["n_states"] == 3 and report["batch"] == 4
    assert sum(r["distinct_histogram"].values()) == 3
    for key in ("multimodal_share", "success_all_samples", "success_first_sample", "holds_a_cube"):
        lo, hi = r[key]["ci95"]
        assert 0.0 <= lo <= r[key]["rate"] <= hi <= 1.0
    assert r["success_all_samples"]["n"] == 12 and r["success_first_sample"]["n"] == 3
    assert 0.0 <= r["covered_cube_share"] + r["no_cube_share"] <= 1.0
    # The split by where the gripper starts adds back up to the overall share.
    n_home = r["states_from_home"]
    parts = [(r["no_cube_share_from_home"], n_home), (r["no_cube_share_after_a_move"], 3 - n_home)]
    assert all((x is None) == (k == 0) for x, k in parts)
    assert abs(sum((x or 0.0) * k for x, k in parts) / 3 - r["no_cube_share"]) < 1e-9
    assert set(r["layout_reliance"]) == {"own_median_m", "other_median_m", "own_within_radius", "other_within_radius"}
    assert json.loads((out / "policy.json").read_text())["results"] == r
    assert "Execution succeeds" in (out / "policy.md").read_text()
    c = r["failure_causes"]
    assert abs(sum(c[k] for k in ("success", "no_cube", "grasp_missed", "held_other", "disturbed")) - 1) < 1e-9
    assert c["success"] == r["success_all_samples"]["rate"]
    assert (out / "samples.png").read_bytes()[:4] == b"\x89PNG"
