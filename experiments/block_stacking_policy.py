"""What the shipped block-stacking DP does unsteered: how multimodal its samples are and how
often they work when executed.

From ``--n-states`` scene states of the kind the demonstrations visit (a random layout after 0-3
scripted moves, gripper empty: :func:`envs.block_stacking.trials.trial_states`, seeded apart from
the shipped trials), the policy draws ``--batch`` unconditional samples (RS, 10 DDIM steps).

* **Multimodality**: the cube each sample goes for (:func:`envs.block_stacking.metrics.targeted_block`:
  the cube under its first close command). Per state, how many distinct cubes the samples go
  for, beside how many cubes are clear (pickable); the share of states whose samples go for at
  least two cubes; and the share of samples that go for a covered cube (one with another on top)
  or for none, overall and split by where the gripper starts: at home (an episode's first pick,
  where only the cubes can tell it where to go) or above the cube it just put down.
* **Does it read the cubes?** (:func:`layout_reliance`) How far each sample's close point is
  from the nearest cube of its own state, beside how far it is from the nearest cube of another
  state's layout: a policy that ignores where the cubes are lands as near the other layout's
  cubes as its own.
* **Unconditional execution success**: every sample is executed from its state in C MuJoCo (the
  plan's first ``n_action_steps`` actions, the steering benchmark's CS rule,
  :func:`envs.block_stacking.metrics.pick_success`): it succeeds if the gripper then holds the
  cube the sample went for and every other cube stayed where it was, upright. Reported over all
  samples and for the first sample of each state (one unconditional execution per state).
* **Why executions fail** (:func:`failure_causes`): each sample's outcome is exactly one of
  success, no cube (it closes on nothing), grasp missed (it goes for a cube but the grasp rule
  does not engage), another cube held, or a cube disturbed (the right cube held, another moved or
  tipped); and how far the plan's close point lies from the centre of the cube it goes for,
  beside the grasp rule's tolerance (:mod:`envs.tabletop.grasp`).

Usage::

    python -m experiments.block_stacking_policy [--dp block_stacking_dp] [--n-states 100]
        [--out results/block_stacking_policy]

Writes ``policy.json``, ``policy.md`` and ``samples.png`` (3-D: cubes, and samples blue -> red
over time) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.plots import pyplot
from benchmarks.runner import CI_COMPILER_OPTIONS, Program, device_info, load_policies, tiny_policies, write_text
from benchmarks.stats import wilson_interval
from envs.block_stacking import metrics
from envs.block_stacking.scene import GRIPPER_HOME
from envs.block_stacking.stacking import SCENE
from envs.block_stacking.planner import DEMO_STYLE, STYLES
from envs.block_stacking.trials import clear_blocks, synthesize_trials
from envs.tabletop import GRASP_TOL_XY, GRASP_TOL_Z, at_grasp_point

__all__ = ["STATE_SEED_OFFSET", "coverage", "failure_causes", "layout_reliance", "main"]

#: The report's states are drawn with ``seed + STATE_SEED_OFFSET``, apart from the shipped trials (seed 0).
STATE_SEED_OFFSET = 1000


def coverage(target: np.ndarray, block_pos: np.ndarray) -> dict[str, np.ndarray]:
    """Per state: distinct cubes the samples go for, clear cubes, and covered/none sample counts.

    Args:
        target: ``(N, B)`` the cube each sample goes for (-1: none).
        block_pos: ``(N, K, 3)`` cube centres per state.

    Returns:
        ``{"distinct": (N,), "clear": (N,), "covered": (N,), "none": (N,)}`` int arrays: distinct
        cubes among the targets (-1 not counted), clear cubes in the state, samples going for a
        covered cube, samples going for no cube.
    """
    target, block_pos = np.asarray(target), np.asarray(block_pos)
    clear = np.stack([clear_blocks(p) for p in block_pos])                      # (N, K)
    distinct = np.array([len(set(t[t >= 0].tolist())) for t in target])
    hit_clear = np.take_along_axis(clear, np.maximum(target, 0), axis=1)
    return {"distinct": distinct, "clear": clear.sum(1),
            "covered": ((target >= 0) & ~hit_clear).sum(1), "none": (target < 0).sum(1)}


def failure_causes(samples: np.ndarray, block_pos: np.ndarray, target: np.ndarray, held: np.ndarray,
                   success: np.ndarray) -> dict:
    """What became of each executed sample, and how precisely its plan closes.

    Args:
        samples: ``(N, B, T, 4)`` actions per state.
        block_pos: ``(N, K, 3)`` cube centres per state.
        target: ``(N, B)`` the cube each sample goes for (-1: none).
        held: ``(N, B)`` the cube held after execution (-1: none).
        success: ``(N, B)`` :func:`envs.block_stacking.metrics.pick_success`.

    Returns:
        Shares of all samples that sum to 1: ``success``, ``no_cube``, ``grasp_missed`` (a cube
        targeted, none held), ``held_other`` and ``disturbed`` (the target held, yet the pick
        failed). Over the samples that go for a cube, the close point's offset from that cube's
        centre: median and 90th percentile of the larger horizontal axis (``xy_median_m``,
        ``xy_p90_m``) and of ``z`` (``z_median_m``, ``z_p90_m``), the share within the grasp
        tolerance on every axis (``close_within_tol``), and of the missed grasps, the share whose
        plan closed within it (``missed_within_tol``: lost in execution, not in the plan); these
        are None when no sample goes for a cube (``missed_within_tol`` when none missed).
    """
    target, held, success = (np.asarray(x).reshape(-1) for x in (target, held, success))
    block_pos = np.asarray(block_pos, np.float64)
    n, b = np.asarray(samples).shape[:2]
    aimed = target >= 0
    missed = aimed & (held < 0)
    other = aimed & (held >= 0) & (held != target)
    shares = {"success": success, "no_cube": ~aimed, "grasp_missed": missed, "held_other": other,
              "disturbed": aimed & (held == target) & ~success}
    out = {k: float(np.mean(v)) for k, v in shares.items()}
    point = metrics.close_point(samples).reshape(n * b, 3)
    cube = np.repeat(block_pos, b, axis=0)[np.arange(n * b), np.maximum(target, 0)]
    off = np.abs(point - cube)
    xy, z = off[:, :2].max(-1)[aimed], off[aimed, 2]
    within = at_grasp_point(point, cube)
    for name, x in (("xy", xy), ("z", z)):
        out[f"{name}_median_m"] = float(np.median(x)) if x.size else None
        out[f"{name}_p90_m"] = float(np.quantile(x, 0.9)) if x.size else None
    out["close_within_tol"] = float(within[aimed].mean()) if aimed.any() else None
    out["missed_within_tol"] = float(within[missed].mean()) if missed.any() else None
    return out


def layout_reliance(samples: np.ndarray, block_pos: np.ndarray) -> dict[str, float] | None:
    """How much the samples' close points follow their own state's cubes.

    Args:
        samples: ``(N, B, T, 4)`` actions per state.
        block_pos: ``(N, K, 3)`` cube centres per state.

    Returns:
        None for fewer than 2 states, else the median horizontal distance (m) from each close
        point (:func:`envs.block_stacking.metrics.close_point`) to the nearest cube of its own
        state (``own_median_m``) and of the next state's layout (``other_median_m``, state
        ``(n + 1) mod N``), and the shares within :data:`~envs.block_stacking.metrics.TARGET_RADIUS`
        of one (``own_within_radius``, ``other_within_radius``).
    """
    block_pos = np.asarray(block_pos, np.float64)
    if len(block_pos) < 2:
        return None
    point = metrics.close_point(samples)[..., None, :2]                          # (N, B, 1, 2)

    def nearest(layouts):
        return np.linalg.norm(point - layouts[:, None, :, :2], axis=-1).min(-1)  # (N, B)

    own, other = nearest(block_pos), nearest(np.roll(block_pos, -1, axis=0))
    return {"own_median_m": float(np.median(own)), "other_median_m": float(np.median(other)),
            "own_within_radius": float((own <= metrics.TARGET_RADIUS).mean()),
            "other_within_radius": float((other <= metrics.TARGET_RADIUS).mean())}


def _rate(x: np.ndarray) -> dict:
    x = np.asarray(x, bool).ravel()
    lo, hi = wilson_interval(int(x.sum()), x.size)
    return {"rate": float(x.mean()), "ci95": [lo, hi], "n": int(x.size)}


def _share(counts: np.ndarray, batch: int):
    """Share of ``batch``-sample states' samples counted, or None for no states."""
    return float(counts.sum() / (counts.size * batch)) if counts.size else None


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def plot_samples(trials, samples: np.ndarray, target: np.ndarray, path: Path, n_show: int = 6) -> None:
    """Unconditional samples from the first ``n_show`` states, in 3-D."""
    from envs.block_stacking.draw import draw

    plt = pyplot()
    n_show = min(n_show, len(trials))
    fig = plt.figure(figsize=(3.0 * n_show, 3.2))
    for c in range(n_show):
        ax = fig.add_subplot(1, n_show, c + 1, projection="3d")
        t = trials[c]
        distinct = sorted(set(target[c][target[c] >= 0].tolist()))
        draw(t.block_pos, t.block_quat, samples[c], ax=ax, title=f"goes for cubes {distinct}")
    fig.suptitle("Unconditional samples (RS), blue -> red over time")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    """CLI entry point; returns the report written as ``policy.json``."""
    ap = argparse.ArgumentParser(prog="python -m experiments.block_stacking_policy",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/block_stacking_policy"))
    ap.add_argument("--dp", default=SCENE.policies["dp"], help="shipped name or pretrained_model folder")
    ap.add_argument("--n-states", type=int, default=100)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planner", choices=STYLES, default=DEMO_STYLE,
                    help="the planner style of the states, the one the policy's demonstrations were made in "
                         "(default %(default)s, the shipped policy's)")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # CI: a tiny random policy
    args = ap.parse_args(argv)
    if args.n_states < 1 or args.batch < 1:
        ap.error("--n-states and --batch must be at least 1")

    t_start = time.perf_counter()
    policy = tiny_policies(SCENE, args.seed)["dp"] if args.tiny else load_policies({"dp": args.dp})["dp"]
    trials = synthesize_trials(args.n_states, args.seed + STATE_SEED_OFFSET, style=args.planner)
    prog = Program(SCENE.tasks["pick"], policy, "rs", trials, args.batch, args.steps, args.seed,
                   compiler_options=CI_COMPILER_OPTIONS if args.tiny else None)
    samples = prog()["actions"]                                                # (N, B, T, 4)
    t_sample = time.perf_counter()
    blocks = np.stack([t.block_pos for t in trials])
    target = metrics.targeted_block(samples, blocks)                           # (N, B)
    cov = coverage(target, blocks)

    n, b = target.shape
    states = np.stack([t.qpos for t in trials]).astype(np.float32)
    rep_states = np.repeat(states, b, axis=0)
    rec = SCENE.world.execute(samples.reshape(n * b, *samples.shape[2:]), rep_states)
    success = metrics.pick_success(rep_states, rec["qpos"][:, -1], rec["held"][:, -1],
                                   target.reshape(-1)).reshape(n, b)
    picked = (rec["held"][:, -1] >= 0).reshape(n, b)
    causes = failure_causes(samples, blocks, target, rec["held"][:, -1].reshape(n, b), success)
    home = np.all(np.abs(states[:, :3] - np.asarray(GRIPPER_HOME, np.float32)) < 1e-6, axis=1)   # (N,)
    t_exec = time.perf_counter()

    results = {
        "multimodal_share": _rate(cov["distinct"] >= 2),
        "mean_distinct_cubes": float(cov["distinct"].mean()),
        "mean_clear_cubes": float(cov["clear"].mean()),
        "distinct_histogram": {str(k): int((cov["distinct"] == k).sum()) for k in range(5)},
        "covered_cube_share": float(cov["covered"].sum() / (n * b)),
        "no_cube_share": float(cov["none"].sum() / (n * b)),
        "no_cube_share_from_home": _share(cov["none"][home], b),
        "no_cube_share_after_a_move": _share(cov["none"][~home], b),
        "states_from_home": int(home.sum()),
        "layout_reliance": layout_reliance(samples, blocks),
        "layout_reliance_from_home": layout_reliance(samples[home], blocks[home]),
        "success_all_samples": _rate(success),
        "success_first_sample": _rate(success[:, 0]),
        "holds_a_cube": _rate(picked),
        "failure_causes": causes,
    }
    info = device_info()
    ms = results["multimodal_share"]
    lines = [f"Block-stacking DP, unconditional (RS): {n} states x {b} samples, {args.steps} DDIM steps, "
             f"{policy.config.n_action_steps} actions executed; device {info['device']}, {info['date'][:10]}.", "",
             "| Measure | Value | 95% interval |", "|---|---|---|",
             f"| States whose samples go for >= 2 cubes | {ms['rate']:.3f} | [{ms['ci95'][0]:.3f}, {ms['ci95'][1]:.3f}] |",
             f"| Distinct cubes per state (mean; clear cubes {results['mean_clear_cubes']:.2f}) | "
             f"{results['mean_distinct_cubes']:.2f} | - |",
             f"| Samples going for a covered cube | {results['covered_cube_share']:.3f} | - |",
             f"| Samples going for no cube | {results['no_cube_share']:.3f} | - |",
             f"| ... from home ({results['states_from_home']} states) | {_fmt(results['no_cube_share_from_home'])} | - |",
             f"| ... after a move ({n - results['states_from_home']} states) | "
             f"{_fmt(results['no_cube_share_after_a_move'])} | - |"]
    for key, label in (("success_all_samples", "Execution succeeds (every sample)"),
                       ("success_first_sample", "Execution succeeds (first sample per state)"),
                       ("holds_a_cube", "Gripper holds a cube afterwards (every sample)")):
        r = results[key]
        lines.append(f"| {label} | {r['rate']:.3f} | [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] |")
    for key, label in (("layout_reliance", "all states"), ("layout_reliance_from_home", "from home")):
        rel = results[key]
        if rel is not None:
            lines.append(f"| Close point to the nearest cube, {label}: own layout / another state's (median, m) | "
                         f"{rel['own_median_m']:.3f} / {rel['other_median_m']:.3f} | - |")
    c = causes
    lines += ["", f"Outcomes of every sample: success {c['success']:.3f}, no cube {c['no_cube']:.3f}, "
              f"grasp missed {c['grasp_missed']:.3f}, another cube held {c['held_other']:.3f}, "
              f"a cube disturbed {c['disturbed']:.3f}."]
    if c["xy_median_m"] is not None:
        missed = "-" if c["missed_within_tol"] is None else f"{c['missed_within_tol']:.3f}"
        lines.append(f"Close point off the cube's centre (samples going for a cube): horizontal median "
                     f"{c['xy_median_m'] * 100:.2f} cm, 90% {c['xy_p90_m'] * 100:.2f} cm; vertical median "
                     f"{c['z_median_m'] * 100:.2f} cm, 90% {c['z_p90_m'] * 100:.2f} cm; within the grasp "
                     f"tolerance ({GRASP_TOL_XY * 100:.0f} cm, {GRASP_TOL_Z * 100:.0f} cm) {c['close_within_tol']:.3f}; "
                     f"missed grasps whose plan closed within it {missed}.")
    hist = ", ".join(f"{k}: {v}" for k, v in results["distinct_histogram"].items())
    lines += ["", f"States by distinct cubes their samples go for: {hist}."]
    table = "\n".join(lines) + "\n"
    report = {**info, "policy": "tiny" if args.tiny else str(args.dp), "n_states": n, "batch": b,
              "num_inference_steps": args.steps, "seed": args.seed, "state_seed": args.seed + STATE_SEED_OFFSET,
              "planner": args.planner,
              "results": results,
              "timing": {"sample_s": round(t_sample - t_start, 3), "execute_s": round(t_exec - t_sample, 3)},
              "wall_s": round(time.perf_counter() - t_start, 3)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "policy.md", table)
    write_text(args.out / "policy.json", json.dumps(report, indent=2) + "\n")
    plot_samples(trials, samples, target, args.out / "samples.png")
    print(table)
    return report


if __name__ == "__main__":
    main()
