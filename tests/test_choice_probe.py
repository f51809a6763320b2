"""experiments/choice_probe.py: the synthetic choose-and-reach task and its measures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import choice_probe as cp


def test_dataset_reaches_one_of_the_observed_points():
    data = cp.make_dataset(cubes=3, episodes=5, seed=2)
    ends = data["episode_ends"]
    assert ends.tolist() == [34, 68, 102, 136, 170]
    for e in range(5):
        rows = slice(ends[e] - 34, ends[e])
        layout = data["observation.environment_state"][rows][0].reshape(3, 3)
        np.testing.assert_array_equal(data["observation.environment_state"][rows], np.tile(layout.ravel(), (34, 1)))
        act = data["action"][rows]
        np.testing.assert_allclose(act[0, :3], cp.HOME, atol=1e-6)            # starts at rest at home
        assert np.min(np.linalg.norm(layout - act[-1, :3], axis=1)) < 1e-6    # ends on one of the points
        assert not act[:, 3].any()
    with pytest.raises(ValueError, match="at least 1"):
        cp.make_dataset(cubes=0, episodes=5)


def test_chance_grows_with_the_points():
    one, four = cp.chance_hit(1, n=50_000), cp.chance_hit(4, n=50_000)
    # One disc of radius 3 cm in a 36 cm square, less what falls off the edges.
    assert 0.8 * np.pi * 0.03**2 / 0.36**2 < one <= np.pi * 0.03**2 / 0.36**2 + 0.002
    assert 3.0 * one < four < 4.0 * one + 0.005


def test_probe_end_to_end_tiny(tmp_path):
    report = cp.main(["--cubes", "2", "--episodes", "8", "--steps", "2", "--batch", "4", "--down-dims", "8,16",
                      "--step-embed", "8", "--n-groups", "4", "--n-states", "2", "--samples", "3",
                      "--out", str(tmp_path), "--fast-compile"])
    r = report["results"]
    assert 0.0 <= r["hit"] <= 1.0 and 0.0 < r["chance"] < 1.0 and r["mean_end_distance_m"] > 0.0
    assert 0.0 <= r["distinct_points_reached"] <= 2.0
    assert json.loads((tmp_path / "probe.json").read_text())["results"] == r


def _oracle(cubes=3, episodes=512):
    # Enough episodes that the min-max statistics span the table (a goal outside them is clipped).
    data = cp.make_dataset(cubes=cubes, episodes=episodes, seed=3)
    cfg = cp.fit_to_data(cp.dp_config(horizon=32, n_obs_steps=2, n_action_steps=30, num_inference_steps=10), data)
    return cp.oracle_policy(cfg, data)


def test_oracle_denoiser_recovers_the_noise_of_a_demonstrated_window():
    policy = _oracle()
    one = cp.make_dataset(cubes=1, episodes=1, seed=4)       # a demonstrated reach and its point
    plan = one["action"][:32]                                 # the window starting at its first frame
    layout = np.concatenate([one["observation.environment_state"][:1], [[0.1, 0.0, 0.025], [-0.1, 0.1, 0.025]]])
    eps_fn = cp.oracle_denoiser(policy, layout)
    x0 = np.asarray(policy.normalize_action(plan.astype(np.float32)))[None]
    noise = np.random.default_rng(0).standard_normal(x0.shape).astype(np.float32)
    a = float(policy.schedule.alphas_cumprod[5])
    x = np.sqrt(a) * x0 + np.sqrt(1 - a) * noise
    # At low noise the posterior is sure which window it came from, so the ε is the one added.
    np.testing.assert_allclose(np.asarray(eps_fn(x, 5)), noise, atol=2e-3)


def test_oracle_through_the_reverse_loop_reaches_every_point():
    res = cp.evaluate(_oracle(), cubes=3, n_states=3, batch=16, seed=1, oracle=True)
    assert res["hit"] >= 0.95 and res["mean_end_distance_m"] < 0.005
    assert res["distinct_points_reached"] >= 2.5  # it chooses among the points, it does not collapse onto one
