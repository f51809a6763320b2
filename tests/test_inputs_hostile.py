"""Files a hostile user hands the loaders, each of which used to load (or fail with a traceback) and
be scored silently wrong: malformed block-stacking and maze trials, broken ``--data`` for the trainer.

Each is refused with one error naming the file, the line (trials) and the field or the problem.
"""

from __future__ import annotations

import json
import math
import re
import zipfile

import numpy as np
import pytest

from envs.block_stacking import trials as bs_trials
from envs.maze2d import trials as maze_trials
from envs.storage import load_npz, save_npz
from itps_jax.train import load_demos, main

PICK = json.loads(bs_trials.DEFAULT_PATH.read_text().splitlines()[0])
PLACE = json.loads((bs_trials.DEFAULT_PATH.parent / "place_trials.jsonl").read_text().splitlines()[0])
NAN = math.nan


def _qpos(**at) -> list:
    """The first shipped pick trial's qpos with entries ``at`` (index -> value) replaced."""
    q = list(PICK["qpos"])
    for i, v in at.items():
        q[int(i[1:])] = v
    return q


def _cube(k: int, pos=None, quat=None) -> list:
    q = list(PICK["qpos"])
    base = 3 + 7 * k
    if pos is not None:
        q[base:base + 3] = pos
    if quat is not None:
        q[base + 3:base + 7] = quat
    return q


# (case, base trial, fields replaced, the field the error must name)
BLOCK_CASES = [
    ("nan_in_qpos", PICK, {"qpos": _qpos(i5=NAN)}, "qpos"),
    ("inf_in_qpos", PICK, {"qpos": _qpos(i0=math.inf)}, "qpos"),
    ("cube_under_the_table", PICK, {"qpos": _cube(1, pos=[0.0, 0.0, -0.2])}, "qpos"),
    ("cube_outside_the_workspace", PICK, {"qpos": _cube(2, pos=[0.6, 0.0, 0.025])}, "qpos"),
    ("gripper_beyond_its_joints", PICK, {"qpos": _qpos(i2=3.0)}, "qpos"),
    ("zero_quaternion", PICK, {"qpos": _cube(0, quat=[0.0, 0.0, 0.0, 0.0])}, "qpos"),
    ("non_unit_quaternion", PICK, {"qpos": _cube(3, quat=[3.0, 0.0, 0.0, 0.0])}, "qpos"),
    ("qpos_of_strings", PICK, {"qpos": [str(v) for v in PICK["qpos"]]}, "qpos"),
    ("intended_block_9_of_4", PICK, {"intended_block": 9}, "intended_block"),
    ("intended_block_negative", PICK, {"intended_block": -1}, "intended_block"),
    ("intended_block_fraction", PICK, {"intended_block": 1.7}, "intended_block"),
    ("intended_block_bool", PICK, {"intended_block": True}, "intended_block"),
    ("target_of_length_2", PICK, {"target": PICK["target"][:2]}, "target"),
    ("target_nan", PICK, {"target": [NAN, 0.0, 0.025]}, "target"),
    ("placement_of_length_4", PLACE, {"placement": PLACE["placement"] + [0.0]}, "placement"),
    ("placement_of_a_pick_of_length_2", PICK, {"placement": [0.0, 0.0]}, "placement"),
    ("placement_without_a_held_cube", PLACE, {"grip": 0.0}, "placement"),
    ("placement_on_the_held_cube", PLACE, {"intended_block": 3}, "intended_block"),
    ("sketch_with_nan", PICK, {"sketch": [[0.0, 0.0, 0.1], [NAN, 0.0, 0.1]]}, "sketch"),
    ("empty_sketch", PICK, {"sketch": []}, "sketch"),
    ("sketch_10_m_away", PICK, {"sketch": [[0.0, 0.0, 0.1], [10.0, 0.0, 0.1]]}, "sketch"),
    ("sketch_of_2d_points", PICK, {"sketch": [[0.0, 0.0], [0.1, 0.0]]}, "sketch"),
    ("grip_above_1", PICK, {"grip": 1.5}, "grip"),
    ("grip_below_0", PICK, {"grip": -0.1}, "grip"),
    ("grip_nan", PICK, {"grip": NAN}, "grip"),
    ("grip_a_string", PICK, {"grip": "0"}, "grip"),
    ("choice_not_a_string", PICK, {"choice": 3}, "choice"),
    ("cuts_not_a_bool", PICK, {"cuts": "no"}, "cuts"),
    ("cuts_an_int", PICK, {"cuts": 1}, "cuts"),
]


@pytest.mark.parametrize("base, fields, name", [c[1:] for c in BLOCK_CASES], ids=[c[0] for c in BLOCK_CASES])
def test_block_stacking_trial_is_refused_naming_file_line_and_field(tmp_path, base, fields, name):
    path = tmp_path / "hostile.jsonl"
    # The second line is the hostile one: the error must name it, not the first.
    path.write_text(json.dumps(PICK) + "\n" + json.dumps({**base, **fields}) + "\n")
    with pytest.raises(ValueError, match=rf"hostile\.jsonl:2: not a block-stacking trial \({name}\b"):
        bs_trials.load_trials(path)


def test_block_stacking_line_that_is_not_an_object_is_refused(tmp_path):
    path = tmp_path / "hostile.jsonl"
    path.write_text('"qpos"\n')
    with pytest.raises(ValueError, match=r"hostile\.jsonl:1: not a block-stacking trial"):
        bs_trials.load_trials(path)


def test_shipped_block_stacking_trials_load_as_before():
    for name in ("paper_trials.jsonl", "cutting_trials.jsonl", "trials.jsonl", "place_trials.jsonl"):
        path = bs_trials.DEFAULT_PATH.parent / name
        got = bs_trials.load_trials(path)
        lines = path.read_text().splitlines()
        assert len(got) == len(lines) == 100
        for t, line in zip(got, lines):
            d = json.loads(line)
            np.testing.assert_array_equal(t.qpos, np.asarray(d["qpos"], np.float32))
            np.testing.assert_array_equal(t.sketch, np.asarray(d["sketch"], np.float32))
            np.testing.assert_array_equal(t.target, np.asarray(d["target"], np.float32))
            assert (t.placement is None) == (d["placement"] is None)
            if t.placement is not None:
                np.testing.assert_array_equal(t.placement, np.asarray(d["placement"], np.float32))
                assert t.held >= 0
            want = (d["grip"], d["intended_block"], d["choice"], d["cuts"])
            assert (t.grip, t.intended_block, t.choice, t.cuts) == want
            assert type(t.grip) is float and type(t.intended_block) is int and type(t.cuts) is bool


def test_synthesized_block_stacking_trials_round_trip(tmp_path):
    trials = bs_trials.synthesize_trials(3, seed=1)
    path = tmp_path / "t.jsonl"
    bs_trials.save_trials(path, trials)
    back = bs_trials.load_trials(path)
    assert [t.intended_block for t in back] == [t.intended_block for t in trials]


MAZE = {"trial_idx": 0, "agent_pos": [150.0, 150.0], "guide": [[150.0, 150.0], [250.0, 150.0]]}
MAZE_CASES = [
    ("agent_pos_nan", {"agent_pos": [NAN, 150.0]}, "agent_pos"),
    ("agent_pos_of_length_3", {"agent_pos": [150.0, 150.0, 1.0]}, "agent_pos"),
    ("agent_pos_nested", {"agent_pos": [[150.0, 150.0]]}, "agent_pos"),
    ("agent_pos_strings", {"agent_pos": ["150", "150"]}, "agent_pos"),
    ("guide_with_inf", {"guide": [[150.0, 150.0], [math.inf, 150.0]]}, "guide"),
    ("guide_of_3d_points", {"guide": [[150.0, 150.0, 0.0], [250.0, 150.0, 0.0]]}, "guide"),
    ("guide_flat", {"guide": [150.0, 150.0, 250.0, 150.0]}, "guide"),
    ("guide_of_bools", {"guide": [[True, False]]}, "guide"),
    ("guide_null", {"guide": None}, "guide"),
]


@pytest.mark.parametrize("fields, name", [c[1:] for c in MAZE_CASES], ids=[c[0] for c in MAZE_CASES])
def test_maze_trial_is_refused_naming_file_line_and_field(tmp_path, fields, name):
    path = tmp_path / "hostile.jsonl"
    path.write_text(json.dumps(MAZE) + "\n" + json.dumps({**MAZE, **fields}) + "\n")
    with pytest.raises(ValueError, match=rf"hostile\.jsonl:2: not an ITPS trial \({name}\b"):
        maze_trials.load_trials(path)


def test_maze_line_that_is_not_an_object_is_refused(tmp_path):
    path = tmp_path / "hostile.jsonl"
    path.write_text("[1, 2]\n")
    with pytest.raises(ValueError, match=r"hostile\.jsonl:1: not an ITPS trial"):
        maze_trials.load_trials(path)


def test_maze_empty_guide_is_still_skipped_or_kept(tmp_path):
    path = tmp_path / "t.jsonl"
    path.write_text(json.dumps(MAZE) + "\n" + json.dumps({**MAZE, "guide": []}) + "\n")
    assert len(maze_trials.load_trials(path)) == 1
    kept = maze_trials.load_trials(path, skip_empty=False)
    assert [t.sketch.shape for t in kept] == [(2, 2), (0, 2)]


def test_shipped_maze_trials_load_as_before():
    lines = maze_trials.DEFAULT_PATH.read_text().splitlines()
    got = maze_trials.load_trials()
    assert len(got) == len(lines) == 100
    for t, line in zip(got, lines):
        d = json.loads(line)
        np.testing.assert_array_equal(t.start, maze_trials.gui_to_maze(np.asarray(d["agent_pos"], np.float64)))
        np.testing.assert_array_equal(t.sketch, maze_trials.gui_to_maze(np.asarray(d["guide"], np.float64)))


# ----------------------------------------------------------------------------- the trainer's --data


def _trainer_npz(path):
    rng = np.random.default_rng(0)
    np.savez(path, **{"observation.state": rng.normal(size=(40, 2)).astype(np.float32),
                      "action": rng.normal(size=(40, 2)).astype(np.float32),
                      "episode_ends": np.array([20, 40])})
    return path


def _cli_error(tmp_path, capsys, data, *extra) -> str:
    with pytest.raises(SystemExit) as exc:
        main(["--policy", "dp", "--data", str(data), "--out", str(tmp_path / "out"), *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("python -m itps_jax.train: error: ")
    assert not (tmp_path / "out").exists()   # refused before the run folder is touched
    return err[-1]


def _truncated(tmp_path):
    whole = _trainer_npz(tmp_path / "whole.npz").read_bytes()
    path = tmp_path / "cut.npz"
    path.write_bytes(whole[: len(whole) // 2])
    return path


def test_truncated_npz_is_one_line_naming_the_file(tmp_path, capsys):
    path = _truncated(tmp_path)
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and "truncated" in line


def test_folder_as_data_is_one_line_naming_it(tmp_path, capsys):
    folder = tmp_path / "demos"
    folder.mkdir()
    line = _cli_error(tmp_path, capsys, folder)
    assert str(folder) in line and "folder" in line


def test_missing_data_is_one_line_naming_it(tmp_path, capsys):
    path = tmp_path / "nosuch.npz"
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and "no such file" in line


def test_text_file_as_data_is_not_called_pickled(tmp_path, capsys):
    path = tmp_path / "demos.txt"
    path.write_text("observation.state,action\n0.1,0.2\n")
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and "not an .npz archive" in line and "pickle" not in line


def test_npy_file_as_data_is_named_as_one(tmp_path, capsys):
    path = tmp_path / "demos.npy"
    np.save(path, np.zeros((4, 2)))
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and ".npy" in line


def test_zip_of_non_arrays_as_data_is_refused(tmp_path, capsys):
    path = tmp_path / "demos.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("observation.state", "not an array")
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and "observation.state" in line


def test_object_array_npz_still_says_pickled(tmp_path, capsys):
    path = tmp_path / "demos.npz"
    np.savez(path, **{"observation.state": np.array([{"a": 1}], dtype=object)})
    line = _cli_error(tmp_path, capsys, path)
    assert str(path) in line and "observation.state" in line and "allow_pickle" in line


def test_unknown_scene_is_still_one_line_listing_the_scenes(tmp_path, capsys):
    path = tmp_path / "maze.npz"
    np.savez(path, observations=np.zeros((4, 2), np.float32), episode_ends=np.array([4]))
    line = _cli_error(tmp_path, capsys, path, "--scene", "nosuch")
    assert "unknown scene 'nosuch'" in line and "maze2d" in line


@pytest.mark.parametrize("loader", [load_demos, load_npz], ids=["train.load_demos", "storage.load_npz"])
def test_loaders_refuse_broken_files_with_errors_naming_them(tmp_path, loader):
    cut = _truncated(tmp_path)
    with pytest.raises(ValueError, match=rf"{re.escape(str(cut))}.*truncated"):
        loader(cut)
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "nosuch.npz"))):
        loader(tmp_path / "nosuch.npz")
    with pytest.raises(IsADirectoryError, match=re.escape(str(tmp_path))):
        loader(tmp_path)
    good = tmp_path / "good.npz"
    save_npz(good, {"a": np.arange(3)})
    np.testing.assert_array_equal(loader(good)["a"], np.arange(3))
