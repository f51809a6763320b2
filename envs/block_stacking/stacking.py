"""Block stacking behind the scene contract (:class:`itps_jax.scenes.Scene`): ``envs.block_stacking.SCENE``.

The paper's second experiment (§IV-B, Table "Block Stacking Results"): a multimodal
pick-and-place policy steered by 3-D sketches toward the cube the user wants picked next.

* Action (4,): the gripper's xyz target (m) and grip (> 0.5 closes). Interactions are 3-D
  (``interaction_dim = 3``): a Sketch or Point constrains the xyz and leaves the grip free.
* Observation: ``observation.state`` (4,) gripper xyz and grip; ``observation.environment_state``
  the four cubes' centres (12), or centres then quaternions (28) for a policy trained on those
  (:func:`envs.block_stacking.scene.policy_inputs`).
* Trials and the synthetic user: :mod:`envs.block_stacking.trials` (pick trials, shipped as
  the default; place trials, ``--trials envs/block_stacking/data/place_trials.jsonl``, where the
  gripper starts holding a cube); metrics: :mod:`envs.block_stacking.metrics`. A method's
  executed sample (the one closest to the sketch) is run through C MuJoCo
  (:func:`envs.tabletop.rollout_actions_c`) from the trial's state, so CS is a physical
  outcome; collisions are MJX's (:func:`envs.block_stacking.plan_collision`).

Example:
    >>> from itps_jax.scenes import load_scene
    >>> scene = load_scene("block_stacking")
    >>> scene.action_dim, scene.interaction_dim, len(scene.load_trials())
    (4, 3, 100)
"""

from __future__ import annotations

import functools
import os
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import itps_jax
from envs.block_stacking import metrics
from envs.block_stacking.collision import finite_plans, plan_collision
from envs.block_stacking.scene import (ACTION_BOUNDS, ACTION_DIM, CUBE_CENTRE_DIMS, ENV_KEY, STATE_KEY, block_grasp_spec, make_model,
                                       policy_env_dim, put_model)
from envs.block_stacking.trials import (DEFAULT_PATH, Trial, load_trials, observation_now, policy_samples_fn,
                                       synthesize_trials, trial_observation)
from itps_jax.scenes import Variant
from envs.tabletop import at_grasp_point, nearest_of, rollout_actions_c

__all__ = ["BlockStacking", "SCENE", "STATE_KEY", "ENV_KEY"]

#: Plans per compiled collision call (a fixed shape, so no batch size recompiles).
_COLLISION_CHUNK = 256


class BlockStacking:
    """The block-stacking scene; see :class:`itps_jax.scenes.Scene` for what each member means."""

    name = "block_stacking"
    action_dim = ACTION_DIM
    interaction_dim = 3
    #: ``{input key: dim}`` a policy is trained on: gripper xyz and grip; the cube centres (4 x 3)
    #: (:func:`envs.block_stacking.scene.policy_inputs`, which also serves a policy that observes
    #: the quaternions too, as the first shipped DP does; :meth:`observation` follows the policy).
    input_dims = {STATE_KEY: 4, ENV_KEY: CUBE_CENTRE_DIMS}
    policies = {"dp": "block_stacking_dp"}
    methods = {"dp": ("rs", "pr", "bi", "gd", "gd_late0", "gd_beta100", "ss")}
    #: GD at the paper's β = 25 (§IV-B: "GD with β_{i≤N} = 25"); SS, not in the paper's table,
    #: at the library's default 60.
    guide_ratio = {"gd": 25.0, "ss": 60.0}
    #: The table's two GD columns. ``gd_late0`` is "β_{i<50} = 0": on for the first half of the
    #: visited steps (i = N..51 of the paper's N = 100; 5 of our 10 DDIM steps), off after. The
    #: paper does not state that variant's β while on; we take 100, the other column's, so that
    #: ``gd_late0`` vs ``gd_beta100`` differ in the schedule alone.
    variants = {"gd_late0": Variant("gd", 100.0, late_off_share=0.5), "gd_beta100": Variant("gd", 100.0)}
    #: The per-trial yes/no outcomes behind each fraction-of-trials metric (evaluate's arrays).
    proportion_metrics = {"ta": "aligned", "cs": "success", "as": "as", "af": "af", "ms": "ms", "mf": "mf"}
    bounds = ACTION_BOUNDS
    default_trials = DEFAULT_PATH

    @functools.cached_property
    def _mx(self):
        return put_model()

    @functools.cached_property
    def _c_model(self):
        model = make_model()
        return model, block_grasp_spec(model)

    @functools.cached_property
    def _collide_chunk(self):
        mx = self._mx
        one = lambda state, plan, held: plan_collision(mx, state, plan, held)[0]  # noqa: E731
        return jax.jit(jax.vmap(one))

    def mjx_model(self):
        return self._mx

    def collision(self, mx, state, plan, held=-1):
        """:func:`envs.block_stacking.plan_collision` of one plan ``(T, 4)`` in a trial's state.

        A block-stacking plan only collides relative to where the cubes are: ``state`` is the
        trial's ``qpos`` (31,) (and ``held`` the held cube); vmap with ``in_axes=(None, 0, 0)``
        over states and plans.

        Raises:
          ValueError: without ``state``.
        """
        if state is None:
            raise ValueError("block stacking checks a plan against the cubes of a trial's state: "
                             "pass state=trial.qpos (31,)")
        per_step = plan_collision(mx, state, plan, held)[0]
        return per_step, per_step.any(-1)

    def collided(self, samples: np.ndarray, states: np.ndarray, held: Optional[np.ndarray] = None) -> np.ndarray:
        """Whether each sample collides: ``samples (N, B, T, 4)``, ``states (N, 31)`` -> ``(N, B)``;
        ``held (N,)`` the cube each trial's gripper holds at the start, carried along (default none)."""
        n, b, t, _ = samples.shape
        plans = finite_plans(samples).reshape(n * b, t, -1)
        st = np.repeat(np.asarray(states, np.float32), b, axis=0)
        hd = np.repeat(np.full(n, -1, np.int32) if held is None else np.asarray(held, np.int32), b)
        out = np.zeros((n * b,), bool)
        for i in range(0, n * b, _COLLISION_CHUNK):
            p, s, h = plans[i:i + _COLLISION_CHUNK], st[i:i + _COLLISION_CHUNK], hd[i:i + _COLLISION_CHUNK]
            k = len(p)
            pad = _COLLISION_CHUNK - k
            if pad:
                p = np.concatenate([p, np.repeat(p[-1:], pad, 0)])
                s = np.concatenate([s, np.repeat(s[-1:], pad, 0)])
                h = np.concatenate([h, np.repeat(h[-1:], pad, 0)])
            out[i:i + k] = np.asarray(self._collide_chunk(jnp.asarray(s), jnp.asarray(p), jnp.asarray(h))).any(-1)[:k]
        return out.reshape(n, b)

    def execute(self, plans: np.ndarray, states: np.ndarray) -> dict:
        """Runs one plan per trial, ``(N, T, 4)`` from ``states (N, 31)``, in C MuJoCo.

        A plan with a non-finite action is replaced by holding the start (it cannot succeed).
        Returns :func:`envs.tabletop.rollout_actions_c`'s ``qpos``, ``grip`` and ``held``.
        """
        model, spec = self._c_model
        plans = np.asarray(plans, np.float64).copy()
        bad = ~np.isfinite(plans).all(axis=(1, 2))
        hold = np.concatenate([states[:, None, :3], np.zeros((len(states), 1, 1))], -1)
        plans[bad] = np.broadcast_to(hold, plans.shape)[bad]
        return rollout_actions_c(model, np.asarray(states, np.float64), plans, spec=spec,
                                 nthread=min(os.cpu_count() or 1, 8))

    def samples_fn(self, policy, batch_size: int = 32, seed: int = 0, num_inference_steps: int = 10):
        """The synthetic user's view of a policy (:func:`envs.block_stacking.trials.policy_samples_fn`)."""
        return policy_samples_fn(policy, batch_size, seed, num_inference_steps)

    def load_trials(self, path=None) -> list[Trial]:
        return load_trials(DEFAULT_PATH if path is None else path)

    def synthesize_trials(self, n: int, seed: int = 0, samples_fn=None) -> list[Trial]:
        return synthesize_trials(n, seed, samples_fn)

    def interaction(self, trial: Trial, method: str, policy):
        """The trial's 3-D Sketch over the reach to the grasp (:func:`envs.block_stacking.metrics.stroke_steps`
        executed steps; OP corrects with its first points, as the library does)."""
        return itps_jax.Sketch(np.asarray(trial.sketch, np.float32),
                               steps=metrics.stroke_steps(policy.config.n_action_steps))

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

    def evaluate(self, method: str, outputs: Mapping[str, np.ndarray], trials: Sequence[Trial], seed: int = 0):
        """TA/CS/AS/AF/MS/MF and collision (:mod:`envs.block_stacking.metrics`): the sample
        closest to each sketch is executed in C MuJoCo from the trial's state. OP is scored on
        the policy's own samples from the restart state.

        Pick trials score the grasp (:func:`~envs.block_stacking.metrics.targeted_block`,
        :func:`~envs.block_stacking.metrics.pick_success`); place trials, whose gripper starts
        holding a cube, the release (:func:`~envs.block_stacking.metrics.placed_on`,
        :func:`~envs.block_stacking.metrics.place_success`).

        Raises:
          ValueError: for a trial set mixing pick and place trials.
        """
        place = {t.placement is not None for t in trials}
        if len(place) != 1:
            raise ValueError("a trial set is either pick trials or place trials: score them apart")
        place = place.pop()
        samples = np.asarray(outputs["policy_actions"] if method == "op" else outputs["actions"])
        states = np.stack([t.qpos for t in trials]).astype(np.float32)
        blocks = np.stack([t.block_pos for t in trials])
        held = np.array([t.held for t in trials])
        if place and (held < 0).any():
            raise ValueError(f"place trials {np.flatnonzero(held < 0).tolist()} do not start holding a cube")
        l2 = np.stack([metrics.sample_l2(s, t.sketch) for s, t in zip(samples, trials)])
        chosen = metrics.closest_sample(l2)
        target = (metrics.placed_on(samples, blocks, held) if place
                  else metrics.targeted_block(samples, blocks))                 # (N, B)
        idx = np.arange(len(trials))
        chosen_target = target[idx, chosen]
        is_aligned = metrics.aligned(chosen_target, np.array([t.intended_block for t in trials]))
        rec = self.execute(samples[idx, chosen], states)
        if place:
            success = metrics.place_success(states, rec["qpos"][:, -1], rec["held"][:, -1], held, chosen_target)
        else:
            success = metrics.pick_success(states, rec["qpos"][:, -1], rec["held"][:, -1], chosen_target)
        collided = self.collided(samples, states, held)
        per = {"l2": l2, "chosen": chosen, "target": target, "aligned": is_aligned, "success": success,
               "collided": collided, "collision": collided.mean(-1),
               **metrics.outcomes(is_aligned, success)}
        return self.summarize(per), per

    def summarize(self, per_trial):
        out = metrics.outcome_rates(per_trial["aligned"], per_trial["success"])
        out["collision"] = float(np.mean(per_trial["collision"]))
        out["min_l2"] = float(np.mean(np.min(np.where(np.isfinite(per_trial["l2"]), per_trial["l2"], np.inf), -1)))
        return out

    def trial_groups(self, trials: Sequence[Trial]) -> dict[str, np.ndarray]:
        cuts = np.array([t.cuts for t in trials], bool)
        return {"cuts_cube": cuts, "clean": ~cuts}

    def view(self, policy=None, **options):
        """The steering page's view (:class:`envs.block_stacking.view.BlockStackingView`) over
        ``policy`` (default: the shipped ``block_stacking_dp``); ``options``: ``trials_path``, ``layout``."""
        from envs.block_stacking.view import BlockStackingView

        return BlockStackingView(self, policy, **options)

    def training_arrays(self, demos):
        """The trainer's arrays from saved demonstrations (:func:`envs.block_stacking.demos.training_arrays`,
        the cubes' centres as the environment state)."""
        from envs.block_stacking.demos import training_arrays

        return training_arrays(demos)

    def draw(self, ax, trial, samples, collided, widths, method: str = "rs") -> None:
        """Table, cubes, samples (blue → red over time; colliding ones thin and pale) and the
        sketch in black, in 3-D (on a 2-D axis, in a 3-D inset that fills it)."""
        from envs.block_stacking.draw import draw as draw3d

        if getattr(ax, "name", "") != "3d":
            # The caller keeps its axis (for titles); the 3-D view fills it as an inset.
            ax.set_axis_off()
            ax = ax.inset_axes([0.0, 0.0, 1.0, 1.0], projection="3d")
        samples = np.asarray(samples)
        ok = ~np.asarray(collided, bool)
        draw3d(trial.block_pos, trial.block_quat, samples[ok] if ok.any() else None,
               sketch=None if trial is None else trial.sketch, ax=ax)
        if (~ok).any():
            for p in samples[~ok]:
                ax.plot(*p[:, :3].T, color="0.7", lw=0.5)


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


SCENE = BlockStacking()
