"""The policy report (`experiments.maze_policies`): start sampling, end cells, and the pipeline on
tiny random policies."""

import json

import numpy as np

from experiments import maze_policies as mp
from envs.maze2d.scene import MAZE2D_LARGE


def test_starts_are_free_and_junctions_branch():
    rng = np.random.default_rng(0)
    starts = mp.random_starts(200, rng)
    assert starts.shape == (200, 2)
    assert not MAZE2D_LARGE[tuple(np.round(starts).astype(int).T)].any()  # jitter stays in the cell
    j = mp.junction_cells()
    assert len(j) > 0 and not MAZE2D_LARGE[tuple(j.T)].any()
    for i, k in j:  # >= 3 free 4-neighbours
        assert sum(MAZE2D_LARGE[i + a, k + b] == 0 for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))) >= 3
    # (1, 1) is a corner (2 free neighbours), never a junction.
    assert not any((j == (1, 1)).all(-1))
    js = mp.junction_starts(3, rng)
    assert js.shape == (3 * len(j), 2) and (np.round(js).astype(int) == np.repeat(j, 3, 0)).all()


def test_end_cells_round_and_clip():
    acts = np.zeros((1, 2, 5, 2))
    acts[0, 0, -1] = (2.4, 3.6)
    acts[0, 1, -1] = (-3.0, 40.0)
    np.testing.assert_array_equal(mp.end_cells(acts)[0], [[2, 4], [0, 11]])


def test_report_end_to_end_tiny(tmp_path):
    out = tmp_path / "pol"
    report = mp.main(["--tiny", "--n-starts", "3", "--per-junction", "1", "--batch", "4", "--out", str(out)])
    assert set(report["results"]) == {"dp", "act"}
    for r in report["results"].values():
        assert 0.0 <= r["collision"] <= r["starts_with_a_colliding_sample"] <= 1.0
        assert 0.0 <= r["multimodal_share"] <= 1.0 and 1.0 <= r["mean_end_cells"] <= 4.0
    assert report["n_starts"] == 3 and report["junction_starts"] == len(mp.junction_cells())
    assert json.loads((out / "policies.json").read_text())["results"] == report["results"]
    assert "| DP |" in (out / "policies.md").read_text()
    assert (out / "samples.png").read_bytes()[:4] == b"\x89PNG"


def test_shipped_dp_stays_off_walls_and_branches():
    """A guard on the shipped weights: the report's two DP properties on a small start set
    (shipped DP, 500 starts: 0.5% collisions, every junction branches)."""
    import itps_jax
    from envs.maze2d import metrics

    policy = itps_jax.load_pretrained("maze2d_dp")
    rng = np.random.default_rng(0)
    starts, jstarts = mp.random_starts(12, rng), mp.junction_starts(1, rng)[:12]
    assert metrics.collides(mp._rs(policy, starts, 16, seed=0)).mean() <= 0.05
    ends = mp.end_cells(mp._rs(policy, jstarts, 16, seed=0))
    assert np.mean([len({tuple(c) for c in e}) >= 2 for e in ends]) >= 0.75
