"""Block stacking's tasks behind the scene contract (:class:`itps_jax.scenes.Task`): **pick**
(the paper's: steer which cube the gripper picks next) and **place** (the gripper starts
holding a cube; steer which cube it is put on), two tasks of one world
(:class:`envs.block_stacking.world.BlockStackingWorld`).

Both are steered by a 3-D sketch (:mod:`envs.block_stacking.trials`) and scored the same way:
the sample closest to the sketch (RS, which reads no sketch: an unranked sample,
:func:`~envs.block_stacking.metrics.executed_sample`) is executed in C MuJoCo from the trial's
state, so CS is a physical outcome, and TA/CS/AS/AF/MS/MF come with the collision rate of the whole batch
(:mod:`envs.block_stacking.metrics`). They differ in what a sample "goes for" and what success
is: the grasp (:func:`~envs.block_stacking.metrics.targeted_block`,
:func:`~envs.block_stacking.metrics.pick_success`) or the release
(:func:`~envs.block_stacking.metrics.placed_on`, :func:`~envs.block_stacking.metrics.place_success`).

Example:
    >>> task = PickTask(BlockStackingWorld())
    >>> task.name, task.interaction_dim, len(task.load_trials())
    ('pick', 3, 100)
"""

from __future__ import annotations

import copy

from pathlib import Path
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import itps_jax
from itps_jax.steering import METHOD_TABLE
from envs.block_stacking import metrics
from envs.block_stacking.scene import CUBE_CENTRE_DIMS, ENV_KEY, STATE_KEY, policy_env_dim
from envs.block_stacking.trials import (DEFAULT_PATH, Trial, load_trials, observation_now, policy_samples_fn,
                                       synthesize_place_trials, synthesize_trials, trial_observation)
from envs.block_stacking.world import BlockStackingWorld
from envs.tabletop import at_grasp_point, nearest_of

__all__ = ["PLACE_PATH", "PickTask", "PlaceTask", "StackingTask"]

#: The shipped place trials.
PLACE_PATH = DEFAULT_PATH.parent / "place_trials.jsonl"


class StackingTask:
    """What pick and place share: the sketch, the observation, OP's observation, the summary.

    Args:
      world: the world the task's plans are checked and executed in.
    """

    name = ""
    interaction_dim = 3
    #: ``{input key: dim}`` a policy is trained on: gripper xyz and grip; the cube centres (4 x 3)
    #: (:func:`envs.block_stacking.scene.policy_inputs`, which also serves a policy that observes
    #: the quaternions too, as the first shipped DP does; :meth:`observation` follows the policy).
    input_dims = {STATE_KEY: 4, ENV_KEY: CUBE_CENTRE_DIMS}
    #: GD at the paper's β = 25 (§IV-B: "GD with β_{i≤N} = 25"); SS, not in the paper's table,
    #: at the library's default 60.
    guide_ratio = {"gd": 25.0, "ss": 60.0}
    #: The per-trial yes/no outcomes behind each fraction-of-trials metric (evaluate's arrays).
    proportion_metrics = {"ta": "aligned", "cs": "success", "as": "as", "af": "af", "ms": "ms", "mf": "mf"}
    default_trials: Path = DEFAULT_PATH
    #: Whether this task's trials start holding a cube (place) or not (pick).
    _holding = False
    #: What a stroke is matched against (:data:`envs.block_stacking.metrics.SPANS`), by steering and ranking alike.
    span = "reach"

    def __init__(self, world: BlockStackingWorld):
        self.world = world

    def with_span(self, span: str) -> "StackingTask":
        """This task with strokes matched over ``span`` (:data:`envs.block_stacking.metrics.SPANS`).

        Raises:
          ValueError: an unknown span.
        """
        if span not in metrics.SPANS:
            raise ValueError(f"span must be one of {metrics.SPANS}, got {span!r}")
        out = copy.copy(self)
        out.span = span
        return out

    def load_trials(self, path=None) -> list[Trial]:
        """The task's trials at ``path`` (default: the shipped ones).

        Raises:
          ValueError: for a file holding the other task's trials (named, with the option that runs them).
        """
        path = self.default_trials if path is None else path
        trials = load_trials(path)
        wrong = self._others(trials)
        if wrong:
            other = "pick" if self._holding else "place"
            raise ValueError(f"{path}: trials {wrong[:5]}{'...' if len(wrong) > 5 else ''} are {other} trials, "
                             f"not {self.name} trials; run them as the {other} task (--task {other})")
        return trials

    def _others(self, trials: Sequence[Trial]) -> list[int]:
        """Indices of the trials that belong to the other task (a place trial holds a cube)."""
        return [i for i, t in enumerate(trials) if (t.placement is not None) != self._holding]

    def samples_fn(self, policy, batch_size: int = 32, seed: int = 0, num_inference_steps: int = 10,
                   scheduler: Optional[str] = None):
        """The synthetic user's view of a policy (:func:`envs.block_stacking.trials.policy_samples_fn`)."""
        return policy_samples_fn(policy, batch_size, seed, num_inference_steps, scheduler)

    def interaction(self, trial: Trial, method: str, policy):
        """The trial's 3-D Sketch over the task's span (:func:`envs.block_stacking.metrics.stroke_steps`
        executed steps; OP corrects with its first points, as the library does)."""
        return itps_jax.Sketch(np.asarray(trial.sketch, np.float32),
                               steps=metrics.stroke_steps(policy.config.n_action_steps, self.span))

    def observation(self, trial: Trial, policy) -> dict:
        """The trial's state, held for n_obs_steps (:func:`envs.block_stacking.trials.trial_observation`)."""
        return trial_observation(trial, policy)

    def op_obs_fn(self, policy, trial: Optional[Trial] = None):
        """OP's observation after a correction: the gripper moved to the correction's last xyz
        (its grip unchanged), the cubes where the observation before the correction had them,
        except a cube the closed gripper holds, which moves with it.

        The held cube is read from the observation (:func:`_held_in_observation`): with the grip
        closed, the cube whose centre lies at the grasp point within the grasp tolerance (the
        grasp weld holds a held cube there, :mod:`envs.tabletop.grasp`).

        Returns ``obs_fn(states (n_obs, 4), obs=None) -> {key: (n_obs, dim)}``, traced, closing
        over nothing traced; ``itps_jax.steer`` passes each sample's observation as ``obs``.
        ``trial=`` fixes one trial's cubes and grip instead, for callers without an observation.

        Raises:
          ValueError (when called): neither ``obs`` nor ``trial`` gives the cubes.
        """
        keys = tuple(policy.config.input_keys)
        fixed = (None if trial is None
                 else {k: jnp.asarray(v) for k, v in observation_now(trial, policy_env_dim(policy)).items()})

        def obs_fn(states, obs=None):
            n = states.shape[0]
            if obs is not None:
                last = {k: jnp.asarray(obs[k])[-1] for k in keys}
            elif fixed is not None:
                last = fixed
            else:
                raise ValueError("block stacking's OP observation needs the cubes: call obs_fn(states, obs) "
                                 "or build it with op_obs_fn(policy, trial=...)")
            now, to = last[STATE_KEY], states[-1, 0:3]
            after = {**{k: last[k] for k in keys}, STATE_KEY: now.at[0:3].set(to)}
            if ENV_KEY in keys:
                env = last[ENV_KEY]
                carried = jnp.where(_held_in_observation(now, env)[:, None], to - now[0:3], 0.0)
                after[ENV_KEY] = env.at[:CUBE_CENTRE_DIMS].add(carried.reshape(-1))
            return {k: jnp.broadcast_to(v, (n,) + v.shape) for k, v in after.items()}

        return obs_fn

    def _targets(self, samples, blocks, held) -> np.ndarray:
        raise NotImplementedError

    def _success(self, states, rec, held, chosen_target) -> np.ndarray:
        raise NotImplementedError

    def evaluate(self, method: str, outputs: Mapping[str, np.ndarray], trials: Sequence[Trial], seed: int = 0):
        """TA/CS/AS/AF/MS/MF and collision (module docstring). OP is scored on the policy's own
        samples from the restart state.

        Raises:
          ValueError: for a trial of the other task.
        """
        wrong = self._others(trials)
        if wrong:
            raise ValueError(f"trials {wrong[:5]} are not {self.name} trials: score each task's trials with its task")
        samples = np.asarray(outputs["policy_actions"] if method == "op" else outputs["actions"])
        states = np.stack([t.qpos for t in trials]).astype(np.float32)
        blocks = np.stack([t.block_pos for t in trials])
        held = np.array([t.held for t in trials])
        l2 = np.stack([metrics.sample_l2(s, t.sketch, self.span) for s, t in zip(samples, trials)])
        chosen = metrics.executed_sample(l2, ranked=METHOD_TABLE[method].needs_z)
        target = self._targets(samples, blocks, held)                          # (N, B)
        idx = np.arange(len(trials))
        chosen_target = target[idx, chosen]
        is_aligned = metrics.aligned(chosen_target, np.array([t.intended_block for t in trials]))
        rec = self.world.execute(samples[idx, chosen], states, np.array([t.grip for t in trials]))
        success = self._success(states, rec, held, chosen_target)
        collided = self.world.collided(samples, states, held)
        per = {"l2": l2, "chosen": chosen, "target": target, "aligned": is_aligned, "success": success,
               "collided": collided, "collision": collided.mean(-1),
               **metrics.outcomes(is_aligned, success)}
        return self.summarize(per), per

    def summarize(self, per_trial):
        out = metrics.outcome_rates(per_trial["aligned"], per_trial["success"])
        out["collision"] = float(np.mean(per_trial["collision"]))
        out["min_l2"] = float(np.mean(np.min(np.where(np.isfinite(per_trial["l2"]), per_trial["l2"], np.inf), -1)))
        return out

    def trial_groups(self, trials: Sequence[Trial], runs=None) -> dict[str, np.ndarray]:
        """``cuts_cube`` / ``clean``: whether the stroke passes through another cube; with
        ``runs`` holding PR's (or RS's: the same batch) per-trial arrays, also ``in_batch`` /
        ``not_in_batch``: whether the batch PR ranks holds a sample that goes for the intended
        cube (:func:`~envs.block_stacking.metrics.batch_holds`) -- PR can only align where it does."""
        cuts = np.array([t.cuts for t in trials], bool)
        groups = {"cuts_cube": cuts, "clean": ~cuts}
        ranked = next((runs[m] for m in ("pr", "rs") if runs and m in runs), None)
        if ranked is not None:
            holds = metrics.batch_holds(ranked["target"], np.array([t.intended_block for t in trials]))
            groups.update(in_batch=holds, not_in_batch=~holds)
        return groups


class PickTask(StackingTask):
    """Pick the cube the user sketches toward (the paper's block-stacking task; the default)."""

    name = "pick"
    default_trials = DEFAULT_PATH

    def synthesize_trials(self, n: int, seed: int = 0, samples_fn=None) -> list[Trial]:
        """:func:`envs.block_stacking.trials.synthesize_trials`."""
        return synthesize_trials(n, seed, samples_fn)

    def _targets(self, samples, blocks, held):
        return metrics.targeted_block(samples, blocks)

    def _success(self, states, rec, held, chosen_target):
        return metrics.pick_success(states, rec["qpos"][:, -1], rec["held"][:, -1], chosen_target)


class PlaceTask(StackingTask):
    """Put the held cube on the cube the user sketches toward (``place_trials.jsonl``)."""

    name = "place"
    default_trials = PLACE_PATH
    _holding = True

    def synthesize_trials(self, n: int, seed: int = 0, samples_fn=None) -> list[Trial]:
        """:func:`envs.block_stacking.trials.synthesize_place_trials`."""
        return synthesize_place_trials(n, seed, samples_fn)

    def _targets(self, samples, blocks, held):
        return metrics.placed_on(samples, blocks, held)

    def _success(self, states, rec, held, chosen_target):
        return metrics.place_success(states, rec["qpos"][:, -1], rec["held"][:, -1], held, chosen_target)


def _held_in_observation(state, env_state) -> jax.Array:
    """Which cube a block-stacking observation shows held: ``(NUM_BLOCKS,)`` bool, at most one.

    Args:
        state: ``(4,)`` the gripper's xyz and grip (``observation.state``).
        env_state: the cubes' centres first (``observation.environment_state``, 12 or 28 values).

    The grip is closed and the cube's centre lies at the grasp point within the grasp rule's
    tolerance (:func:`envs.tabletop.at_grasp_point`); of several, the nearest
    (:func:`envs.tabletop.nearest_of`, as the grasp rule chooses). Traced.
    """
    state, env_state = jnp.asarray(state), jnp.asarray(env_state)
    centres = env_state[:CUBE_CENTRE_DIMS].reshape(-1, 3)
    return nearest_of(state[0:3], centres, at_grasp_point(state[0:3], centres)) & (state[3] > 0.5)


