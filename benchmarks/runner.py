"""What every benchmark shares: compiled steering programs over a scene's trials, policies,
the device record and atomic result files.

:class:`Program` is one policy x method over a fixed trial set, run by the library's one
compiled program (:class:`itps_jax.program.SteerProgram`). Its inputs come from a scene's
task (:class:`itps_jax.scenes.Task`): each trial's interaction, observation and OP's observation
function.
"""

from __future__ import annotations

import datetime
import os
import platform
import time
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

import itps_jax
from itps_jax.checkpoints import atomic_write_bytes
from itps_jax.program import SteerProgram, stack_trials
from itps_jax.scenes import task_of

__all__ = [
    "CPU_CHUNK", "CI_COMPILER_OPTIONS", "Program", "default_chunk", "device_info", "load_policies", "skips_role",
    "random_variables", "tiny_policies", "trial_inputs", "write_text",
]

#: Trials per compiled call on a CPU (``--chunk`` default there; other devices take all at once):
#: B = 320 stays in cache -- SS 1.9x faster than B = 3200 for the bf16 gemm U-Net; float32 is
#: indifferent.
CPU_CHUNK = 10
#: ``--tiny`` (CI) only: the run checks the pipeline, not speed, and -O0 halves XLA's CPU compile time.
CI_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def write_text(path: Path, text: str) -> None:
    """Writes a result file atomically (a killed run never leaves half a table)."""
    atomic_write_bytes(Path(path), text.encode())


def device_info() -> dict:
    """What ran the benchmark: JAX device, host, versions, date."""
    d = jax.devices()[0]
    return {"device": d.device_kind, "platform": d.platform, "n_devices": jax.device_count(),
            "host_cpus": os.cpu_count(), "machine": platform.machine(), "jax": jax.__version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def default_chunk(chunk: Optional[int], platform: str) -> int:
    """``--chunk`` as given, else :data:`CPU_CHUNK` on a CPU and 0 (all trials at once) elsewhere."""
    if chunk is not None:
        return chunk
    return CPU_CHUNK if platform == "cpu" else 0


def random_variables(init_fn, key, *args):
    """Random Flax variables of init_fn's structure, without running (compiling) the initialisers.

    Shapes come from ``jax.eval_shape``; weights are N(0, 1/fan_in), norm scales 1, biases 0. A
    test policy only needs finite, input-dependent outputs, and this takes milliseconds where
    running the initialisers costs tens of seconds of per-op compiles on a small CPU.
    """
    shapes = jax.eval_shape(init_fn, key, *args)
    leaves, tree = jax.tree_util.tree_flatten_with_path(shapes)
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    out = []
    for path, leaf in leaves:
        name = str(path[-1])
        if "scale" in name:
            v = np.ones(leaf.shape)
        elif "bias" in name:
            v = np.zeros(leaf.shape)
        else:
            v = rng.normal(0.0, 1.0 / np.sqrt(max(1, int(np.prod(leaf.shape[:-1])))), leaf.shape)
        out.append(jnp.asarray(v, leaf.dtype))
    return jax.tree_util.tree_unflatten(tree, out)


def tiny_policies(scene, seed: int = 0) -> dict:
    """Tiny random DP (horizon 16) and ACT (chunk 8) in the scene's action space, for CI only.

    Both observe the scene's first task's ``input_dims`` and are normalised to its world's
    ``bounds`` (min-max for the
    DP, mean-std for ACT; an input of another size than the action to [-1, 1]); their samples
    are noise, they exercise the pipeline in seconds. Only the roles in ``scene.policies`` are
    returned.
    """
    from itps_jax import ACTConfig, ACTPolicy, DiffusionConfig, DiffusionPolicy

    d = scene.world.action_dim
    lo, hi = (np.asarray(b, np.float32) for b in scene.world.bounds)
    keys = ("observation.state", "observation.environment_state", "action")
    dims = dict(task_of(scene).input_dims)
    shapes = dict(input_shapes={k: (dims[k],) for k in keys[:2]}, output_shapes={"action": (d,)})
    k_dp, k_act = jax.random.split(jax.random.key(seed))
    dcfg = DiffusionConfig(horizon=16, n_action_steps=15, down_dims=(8, 16), kernel_size=3, n_groups=4,
                           diffusion_step_embed_dim=8, noise_scheduler_type="DDIM", num_inference_steps=10,
                           **shapes)
    dp = DiffusionPolicy(params=None, stats=None, config=dcfg)
    dp_params = random_variables(dp.unet.init, k_dp, jnp.zeros((1, 16, d)), jnp.zeros((1,), jnp.int32),
                                 jnp.zeros((1, dcfg.global_cond_dim)))
    acfg = ACTConfig(chunk_size=8, n_action_steps=8, dim_model=16, n_heads=2, dim_feedforward=32,
                     n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4, dropout=0.0,
                     **shapes)
    act = ACTPolicy(params=None, stats=None, config=acfg)
    act_params = random_variables(act.model.init, k_act, jnp.zeros((1, dims[keys[0]])), jnp.zeros((1, dims[keys[1]])),
                                  jnp.zeros((1, 4)))
    sized = {k: (lo, hi) if k == "action" or dims[k] == d else (-np.ones(dims[k], np.float32), np.ones(dims[k], np.float32))
             for k in keys}
    min_max = {k: {"min": jnp.asarray(a), "max": jnp.asarray(b)} for k, (a, b) in sized.items()}
    mean_std = {k: {"mean": jnp.asarray((a + b) / 2), "std": jnp.asarray((b - a) / 4)} for k, (a, b) in sized.items()}
    out = {"act": ACTPolicy(params=act_params, stats=mean_std, config=acfg),
           "dp": DiffusionPolicy(params=dp_params, stats=min_max, config=dcfg)}
    return {role: p for role, p in out.items() if role in scene.policies}


def skips_role(src) -> bool:
    """Whether a policy source (``--dp``, ``--act``) skips its role: ``None``, empty or ``"none"``."""
    return not src or str(src).lower() == "none"


def load_policies(sources: dict) -> dict:
    """``{role: policy}`` from ``{role: shipped name or folder}``; a role :func:`skips_role` is left out."""
    return {role: itps_jax.load_pretrained(src) for role, src in sources.items() if not skips_role(src)}


def trial_inputs(task, policy, trials: Sequence, method: str):
    """Stacked fixed-shape inputs for N trials: ``(Interaction with leading N, obs {key: (N, n_obs, dim)})``.

    Every method gets the task's interaction for the trial (RS ignores it but reports its cost;
    OP gets the task's correction) and the task's observation at the trial's start.
    """
    inter = stack_trials([itps_jax.prepare_interaction(policy, task.interaction(t, method, policy)) for t in trials])
    obs = [task.observation(t, policy) for t in trials]
    return inter, {k: jnp.asarray(np.stack([o[k] for o in obs])) for k in policy.config.input_keys}


def _plan_outputs(pol, out) -> dict:
    """What the benchmarks keep of a trial: the executed actions and the policy's own samples.

    OP's output splices the correction in front; the reference scores the policy's own samples
    from the restart state, which are the plan's action steps. (``out.info`` stays inside:
    returning it changes how XLA fuses, and so rounds, the policy's forward pass.)
    """
    return {"actions": out.actions, "policy_actions": pol.unnormalize_action(pol.action_slice(out.plan))}


class Program:
    """One policy x method over a fixed set of a task's trials (:class:`itps_jax.scenes.Task`): the library's compiled program
    (:class:`itps_jax.program.SteerProgram`: vmap over trials, padding, sharding, compile cache)
    with the trials' inputs and keys.

    β is a traced argument, always one value per visited denoising step (``(S,)`` float32; a
    scalar is repeated), so a scalar β, a schedule such as β off for the later steps
    (:class:`benchmarks.sweep.Variant`) and a re-run all reuse the one executable compiled per chunk
    size. Per-trial keys are ``split(key(seed), N)`` whatever the method, so RS and PR see the
    same draws (as the reference, which seeds every inference alike) and a β sweep changes only β.
    The trial axis is sharded over ``devices`` (:class:`~itps_jax.program.SteerProgram`).

    Attributes:
      program: the :class:`~itps_jax.program.SteerProgram`.
      compile_s, executables: compile seconds and executables per (padded) chunk size.
      mesh, n_devices: the ``"trials"`` mesh and its size.
      n_visit: S, the denoising steps the method visits (1 for ACT), the length of β.
    """

    def __init__(self, task, policy, method: str, trials: Sequence, batch_size: int = 32,
                 num_inference_steps: int = 10, seed: int = 0, chunk: int = 0,
                 compiler_options: Optional[dict] = None, devices: Optional[Sequence] = None):
        self.method, self.n = method, len(trials)
        self.batch_size, self.chunk = batch_size, (chunk or self.n)
        self.program = SteerProgram(policy, method, batch_size=batch_size, num_inference_steps=num_inference_steps,
                                    obs_fn=task.op_obs_fn(policy) if method == "op" else None,
                                    output=_plan_outputs, compiler_options=compiler_options, devices=devices)
        self.compiler_options = compiler_options
        self.mesh, self.n_devices, self.n_visit = self.program.mesh, self.program.n_devices, self.program.n_visit
        self.executables, self.compile_s = self.program.executables, self.program.compile_s
        self.policy = policy
        self._task = task
        self.inter, self.obs = trial_inputs(task, policy, trials, method)
        self.keys = jax.random.split(jax.random.key(seed), self.n)

    def retarget(self, trials: Sequence) -> None:
        """Puts another set of as many trials (the same trials with other interactions, say) in
        place of the program's, keeping its compiled executables and per-trial keys: a call then
        gives what a new Program on ``trials`` would, without compiling again.

        Raises:
          ValueError: for a different number of trials.
        """
        if len(trials) != self.n:
            raise ValueError(f"retarget needs {self.n} trials, got {len(trials)}")
        self.inter, self.obs = trial_inputs(self._task, self.policy, trials, self.method)

    def guide_ratios(self, beta) -> np.ndarray:
        """β as the program takes it: ``(S,)`` float32 from a scalar (repeated) or an ``(S,)`` schedule.

        Raises:
          ValueError: for a schedule of another length than the visited steps.
        """
        return self.program.guide_ratios(beta)

    def args(self, idx, beta):
        """The compiled call's arguments for trials ``idx`` at guide ratio ``beta`` (a scalar or
        ``(S,)``), placed."""
        take = lambda t: jax.tree.map(lambda a: a[idx], t)  # noqa: E731
        return self.program.place(self.policy, take(self.inter), take(self.obs), take(self.keys),
                                  self.guide_ratios(beta))

    def padded(self, size: int) -> int:
        """``size`` rounded up to a multiple of the device count (the trials per call)."""
        return self.program.padded(size)

    def compiled(self, size: int):
        """The program compiled for ``size`` trials per call, padded to :meth:`padded` (timed once)."""
        return self.program.compiled(*self.args(np.minimum(np.arange(self.padded(size)), self.n - 1), 0.0))

    def __call__(self, beta=0.0, n: Optional[int] = None, chunk: Optional[int] = None,
                 desc: Optional[str] = None, leave: bool = True) -> dict:
        """Runs the first ``n`` trials (default all) at ``beta``, a scalar or one β per visited step
        (:meth:`guide_ratios`); returns numpy ``(n, B, T, D)`` arrays, ``chunk`` trials per call
        (default the program's), padded as :class:`~itps_jax.program.SteerProgram` pads.
        """
        n = self.n if n is None else n
        take = lambda t: jax.tree.map(lambda a: a[:n], t)  # noqa: E731
        with tqdm(total=n, desc=desc, unit="trial", leave=leave, disable=desc is None) as bar:
            return self.program(self.policy, take(self.inter), take(self.obs), take(self.keys),
                                self.guide_ratios(beta), chunk=min(chunk or self.chunk, n), progress=bar.update)
