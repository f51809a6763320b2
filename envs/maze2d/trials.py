"""Sketch-steering trials in the published ITPS format, and a synthetic user that draws them.

The published ITPS maze experiment replays JSON-lines files written by its pygame GUI
(``interact_maze2d.py``): one object per line with ``agent_pos`` (the agent, a GUI point) and
``guide`` (the sketch, a list of GUI points), plus fields this module ignores (``trial_idx``,
``pred_traj``, ``collisions``). A GUI point is ``[gui_x, gui_y]`` in the 1200 x 900 window and
maps to maze units (``x`` = grid row, ``y`` = grid column, cell centres at integers) by

    x = gui_y / 900 * 9 - 0.5,    y = gui_x / 1200 * 12 - 0.5.

The human trials of the paper are not published, so :func:`synthesize_trials` stands in for the
user (see its docstring), and ``envs/maze2d/data/trials.jsonl`` holds 100 of its trials::

    python -m envs.maze2d.trials --n 100 --seed 0
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from envs.maze2d.scene import MAZE2D_LARGE, free_cells
from envs.storage import json_array

__all__ = [
    "GUI_SIZE", "DEFAULT_PATH", "Trial", "gui_to_maze", "maze_to_gui", "load_trials", "save_trials",
    "synthesize_trials", "sketch_collides",
]

#: The reference GUI window, (width, height) in pixels.
GUI_SIZE = (1200, 900)
#: The shipped synthetic trials.
DEFAULT_PATH = Path(__file__).parent / "data" / "trials.jsonl"
# The reference puts cell centres at integers, so pixel 0 is half a cell before centre 0.
_OFFSET = 0.5


class Trial(NamedTuple):
    """One steering trial in maze units.

    Attributes:
      start: ``(2,)`` the agent's position.
      sketch: ``(L, 2)`` the user's sketch, in drawing order.
    """

    start: np.ndarray
    sketch: np.ndarray


def gui_to_maze(gui, grid_shape: Sequence[int] = MAZE2D_LARGE.shape) -> np.ndarray:
    """GUI pixels ``[..., (gui_x, gui_y)]`` to maze units ``[..., (x, y)]``.

    Example:
      >>> gui_to_maze([150.0, 150.0]).tolist()
      [1.0, 1.0]
    """
    g = np.asarray(gui, np.float64)
    rows, cols = grid_shape
    x = g[..., 1] / GUI_SIZE[1] * rows - _OFFSET
    y = g[..., 0] / GUI_SIZE[0] * cols - _OFFSET
    return np.stack([x, y], -1)


def maze_to_gui(xy, grid_shape: Sequence[int] = MAZE2D_LARGE.shape) -> np.ndarray:
    """Maze units ``[..., (x, y)]`` to GUI pixels ``[..., (gui_x, gui_y)]`` (inverse of :func:`gui_to_maze`).

    Example:
      >>> maze_to_gui([1.0, 1.0]).tolist()
      [150.0, 150.0]
    """
    m = np.asarray(xy, np.float64)
    rows, cols = grid_shape
    gx = (m[..., 1] + _OFFSET) * GUI_SIZE[0] / cols
    gy = (m[..., 0] + _OFFSET) * GUI_SIZE[1] / rows
    return np.stack([gx, gy], -1)


def load_trials(path=DEFAULT_PATH, skip_empty: bool = True) -> list[Trial]:
    """Reads an ITPS trial file (JSON lines, GUI pixels) into maze-unit :class:`Trial` s.

    Args:
      path: the ``.jsonl`` file (default: the shipped synthetic trials).
      skip_empty: drop trials without a sketch (``"guide": []``), as the reference replay does.

    Returns:
      The trials in file order (the reference replay shuffles them with seed 0; the metrics
      average over trials, so order does not matter).

    Raises:
      ValueError: ``path:line: not an ITPS trial (field ...)``: a line that is not a JSON object
        with ``agent_pos`` a finite ``[gui_x, gui_y]`` and ``guide`` a list of them (or empty).
    """
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file of JSON lines") from None
    trials = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            if not isinstance(entry, dict):
                raise ValueError(f"a line must be a JSON object, got {type(entry).__name__}")
            missing = [k for k in ("agent_pos", "guide") if k not in entry]
            if missing:
                raise ValueError(f"{missing[0]} missing")
            start = gui_to_maze(json_array(entry["agent_pos"], "agent_pos", (2,)))
            # The GUI writes a trial without a sketch as an empty list.
            guide = (np.zeros((0, 2)) if entry["guide"] == [] else json_array(entry["guide"], "guide", (None, 2)))
        except (TypeError, ValueError, RecursionError) as e:      # json.JSONDecodeError is a ValueError
            raise ValueError(f"{path}:{n}: not an ITPS trial ({e}).") from None
        if len(guide) == 0 and skip_empty:
            continue
        trials.append(Trial(start=start, sketch=gui_to_maze(guide)))
    return trials


def _gui_list(points: np.ndarray) -> list:
    # Six decimals hide the float noise of maze -> pixel conversion (349.99999999999994 -> 350.0)
    # while staying far below a pixel, so the file reads like the GUI's own.
    return np.round(maze_to_gui(points), 6).tolist()


def save_trials(path, trials: Iterable[Trial]) -> Path:
    """Writes trials as an ITPS trial file (GUI pixels), atomically.

    Example:
      >>> save_trials("/tmp/t.jsonl", synthesize_trials(2, seed=0))  # doctest: +SKIP
    """
    from itps_jax.checkpoints import atomic_write_bytes

    lines = [json.dumps({"trial_idx": i, "agent_pos": _gui_list(np.asarray(t.start).reshape(2)),
                         "guide": _gui_list(np.asarray(t.sketch).reshape(-1, 2))})
             for i, t in enumerate(trials)]
    path = Path(path)
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path


def sketch_collides(sketch, grid: np.ndarray = MAZE2D_LARGE) -> bool:
    """Whether any sketch point's rounded cell is a wall (the reference's grid rule)."""
    from envs.maze2d.metrics import collides

    return bool(collides(np.asarray(sketch)[None], grid)[0])


# ----------------------------------------------------------------------------- synthetic user


def _bfs(grid: np.ndarray, start: tuple[int, int]) -> dict:
    """Parent pointers of a 4-connected BFS over free cells (value None at the root)."""
    parent, queue = {start: None}, collections.deque([start])
    while queue:
        i, j = queue.popleft()
        for c in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= c[0] < grid.shape[0] and 0 <= c[1] < grid.shape[1] and grid[c] == 0 and c not in parent:
                parent[c] = (i, j)
                queue.append(c)
    return parent


def _path_to(parent: dict, cell) -> list:
    path = [cell]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


def _chaikin(points: np.ndarray, rounds: int = 2) -> np.ndarray:
    """Corner cutting: a hand rounds corners instead of turning on the spot."""
    for _ in range(rounds):
        q, r = 0.75 * points[:-1] + 0.25 * points[1:], 0.25 * points[:-1] + 0.75 * points[1:]
        points = np.concatenate([points[:1], np.stack([q, r], 1).reshape(-1, 2), points[-1:]])
    return points


def _hand_samples(curve: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points along a polyline at uneven, mouse-like spacing, with smooth tremor."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    # Speed: slow at the ends, fast in the middle, irregular event timing (log-normal gaps).
    u = np.linspace(0.0, 1.0, n - 1)
    gaps = (0.3 + np.sin(np.pi * u)) * rng.lognormal(0.0, 0.4, n - 1)
    s = np.concatenate([[0.0], np.cumsum(gaps)]) / np.sum(gaps) * arc[-1]
    pts = np.stack([np.interp(s, arc, curve[:, k]) for k in range(2)], -1)
    # Tremor: low-passed white noise (moving average over 7 events), zero at the pen-down point.
    noise = rng.normal(0.0, 0.12, (n + 6, 2))
    tremor = np.stack([np.convolve(noise[:, k], np.ones(7) / 7, "valid") for k in range(2)], -1)
    return pts + (tremor - tremor[:1]) * np.minimum(1.0, np.arange(n) / 5)[:, None]


def synthesize_trials(n: int, seed: int = 0, grid: np.ndarray = MAZE2D_LARGE,
                      p_follow: float = 0.5) -> list[Trial]:
    """A synthetic user: n sketch trials, deterministic for a seed.

    Each trial starts at a uniformly random free cell, jittered by up to 0.3 inside it, and
    picks a target cell 2-5 BFS steps away (distance first, then a cell at that distance, both
    uniform). The sketch, of L ~ U{30..80} points, starts at the agent and either

    * follows the corridor (probability ``p_follow``): the BFS path's cell centres, each
      jittered by up to 0.15, corners rounded (Chaikin) as a hand does; or
    * cuts across: a straight or gently curved stroke (quadratic Bezier whose control point is
      pushed sideways by N(0, 0.15 x length)) straight to the target, through walls or not.

    Points are spaced unevenly (slow at the ends, log-normal gaps) with a smooth tremor of a
    few hundredths of a cell, then rounded to whole GUI pixels like mouse events, so a saved file
    reloads exactly. Corridor sketches stay in free cells (by the grid rule); about 70% of cuts
    cross a wall (targets 2-5 steps away are often in plain sight), so with ``p_follow=0.5``
    about a third of the sketches collide (31 of the 100 shipped trials).

    Args:
      n: number of trials.
      seed: seed of the ``np.random.default_rng`` stream.
      grid: the maze (1 = wall).
      p_follow: share of corridor-following sketches.

    Returns:
      ``n`` :class:`Trial` s in maze units.
    """
    rng = np.random.default_rng(seed)
    grid = np.asarray(grid)
    cells = free_cells(grid)
    trials = []
    for _ in range(n):
        cell = tuple(int(c) for c in cells[rng.integers(len(cells))])
        start = np.asarray(cell, np.float64) + rng.uniform(-0.3, 0.3, 2)
        parent = _bfs(grid, cell)
        by_dist = collections.defaultdict(list)
        for c in parent:
            by_dist[len(_path_to(parent, c)) - 1].append(c)
        dists = [d for d in range(2, 6) if by_dist[d]] or [max(by_dist)]
        target = by_dist[dists[rng.integers(len(dists))]]
        target = target[rng.integers(len(target))]
        end = np.asarray(target, np.float64) + rng.uniform(-0.2, 0.2, 2)
        if rng.random() < p_follow:
            mids = np.asarray(_path_to(parent, target)[1:-1], np.float64).reshape(-1, 2)
            mids = mids + rng.uniform(-0.15, 0.15, mids.shape)
            curve = _chaikin(np.concatenate([start[None], mids, end[None]]))
        else:
            d = end - start
            ctrl = (start + end) / 2 + np.array([-d[1], d[0]]) * rng.normal(0.0, 0.15)
            w = np.linspace(0.0, 1.0, 200)[:, None]
            curve = (1 - w) ** 2 * start + 2 * w * (1 - w) * ctrl + w ** 2 * end
        sketch = _hand_samples(curve, int(rng.integers(30, 81)), rng)
        # Mouse events are whole pixels.
        trials.append(Trial(start=gui_to_maze(np.round(maze_to_gui(start))),
                            sketch=gui_to_maze(np.round(maze_to_gui(sketch)))))
    return trials


def main(argv=None):
    """CLI: write synthetic trials and report how many sketches collide."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH)
    args = ap.parse_args(argv)
    trials = synthesize_trials(args.n, args.seed)
    save_trials(args.out, trials)
    share = np.mean([sketch_collides(t.sketch) for t in trials])
    lengths = [len(t.sketch) for t in trials]
    print(f"wrote {len(trials)} trials to {args.out}; sketch length {min(lengths)}-{max(lengths)}; "
          f"{share:.0%} of sketches collide (grid rule)")


if __name__ == "__main__":
    main()
