"""One compiled steering program over many trials: ``jit(vmap(build_steer(...)))``.

:func:`steer` serves one interaction; whoever steers many at once (a benchmark's trial set, the
towers of a full-tower run, the steering page's requests) runs them through a
:class:`SteerProgram`. It holds, in one place, what each of those callers needs:

* **vmap over trials**: interactions, observations and keys carry a leading trial axis; the
  policy and β (``(S,)``, one value per visited denoising step) are shared, and traced, so a new
  β or a new set of interactions never recompiles;
* **padding**: a call's trials are split into chunks of one fixed size, rounded up to a multiple
  of the device count, and the last chunk is padded by repeating its final trial (the padding is
  dropped from the result), so one executable serves every trial count;
* **sharding**: the trial axis is split over the devices along a 1-D ``"trials"`` mesh
  (``NamedSharding(mesh, P("trials"))``), the policy and β replicated; with one device the
  program is the unsharded one;
* **the compile cache**: executables by chunk size, with their compile seconds, and
  :func:`cached_program`, one program per policy configuration and static setting.

Example:
    >>> prog = SteerProgram(policy, "ss", batch_size=32)  # doctest: +SKIP
    >>> out = prog(policy, inters, obs, keys, prog.guide_ratios(None))  # doctest: +SKIP
    >>> out.actions.shape  # (N, B, T, D) numpy  # doctest: +SKIP
"""

from __future__ import annotations

import collections
import time
from typing import Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from itps_jax.policies.diffusion import DiffusionPolicy
from itps_jax.steering import build_steer, guide_schedule

__all__ = ["SteerProgram", "actions_output", "cached_program", "stack_trials"]

#: Programs :func:`cached_program` keeps (each static setting is a program of its own).
MAX_CACHED = 32


def actions_output(pol, out):
    """A :class:`SteerProgram` ``output`` that keeps the executed actions ``(B, T, D)`` alone."""
    return out.actions


def stack_trials(items: Sequence) -> object:
    """Stacks per-trial pytrees (interactions, observation dicts) along a new leading trial axis."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


class SteerProgram:
    """A steering method compiled once and vmapped over trials.

    Args:
      policy: the policy whose configuration fixes the program (its weights are an argument of
        every call, so other weights of the same configuration reuse it).
      method: the steering method (``itps_jax.METHODS``).
      batch_size: B, samples per trial.
      num_inference_steps: N for a diffusion policy (ignored for ACT, which predicts in one pass).
      mcmc_steps: M for SS.
      obs_fn: OP's observation function (``itps_jax.steer``'s ``obs_fn``).
      output: ``(policy, SteerOutput) -> pytree``, what each trial returns (default the whole
        :class:`~itps_jax.SteerOutput`). Returning less can change how XLA fuses, and so rounds,
        the computation: a caller that pins results bit for bit keeps its ``output``.
      compiler_options: XLA options for ``Lowered.compile``.
      devices: the devices the trial axis is split over (default all of ``jax.devices()``).

    Attributes:
      method, n_visit: the method and its visited denoising steps S (1 for ACT), β's length.
      traces: how many times the program was traced (one per compile).
      compile_s: compile seconds per chunk size.
      n_devices: the size of the ``"trials"`` mesh.
    """

    def __init__(self, policy, method: str, *, batch_size: int = 32, num_inference_steps: Optional[int] = None,
                 mcmc_steps: Optional[int] = None, obs_fn: Optional[Callable] = None,
                 output: Optional[Callable] = None, compiler_options: Optional[dict] = None,
                 devices: Optional[Sequence] = None):
        steps = num_inference_steps if isinstance(policy, DiffusionPolicy) else None
        run = build_steer(policy, method, batch_size=batch_size, num_inference_steps=steps,
                          mcmc_steps=mcmc_steps, obs_fn=obs_fn)
        self.method, self.batch_size, self.n_visit = run.method, batch_size, len(run.timesteps)
        self.compiler_options = compiler_options
        self.traces = 0
        take = output if output is not None else (lambda pol, out: out)

        def one(pol, inter, obs, key, beta):
            self.traces += 1          # a Python side effect: it runs when traced, never when run
            return take(pol, run(pol, inter, obs, key, beta))

        self.mesh = Mesh(np.asarray(jax.devices() if devices is None else devices), ("trials",))
        self.n_devices = self.mesh.size
        self._by_trial, self._repl = NamedSharding(self.mesh, P("trials")), NamedSharding(self.mesh, P())
        t, r = self._by_trial, self._repl
        self._fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, None)),
                           in_shardings=(r, t, t, t, r), out_shardings=t)
        self.executables, self.compile_s = {}, {}

    def guide_ratios(self, beta, defaults: Optional[Mapping[str, float]] = None) -> np.ndarray:
        """β as the program takes it (:func:`itps_jax.steering.guide_schedule`): ``(S,)`` float32
        from a scalar, a schedule, or None (``defaults``' β for the method, a scene's)."""
        return guide_schedule(self.method, beta, self.n_visit, defaults)

    def padded(self, size: int) -> int:
        """``size`` rounded up to a multiple of the device count (the trials per call)."""
        return -(-int(size) // self.n_devices) * self.n_devices

    def place(self, policy, inter, obs, keys, beta) -> tuple:
        """A call's arguments placed on the mesh: the trial-axis inputs split, the rest replicated."""
        put = lambda x: jax.device_put(x, self._by_trial)  # noqa: E731
        return (jax.device_put(policy, self._repl), put(inter), put(obs), put(keys),
                jax.device_put(jnp.asarray(beta, jnp.float32), self._repl))

    def compiled(self, policy, inter, obs, keys, beta):
        """The executable for these placed arguments' trial count, compiled (and timed) once."""
        size = int(keys.shape[0])
        if size not in self.executables:
            t0 = time.perf_counter()
            lowered = self._fn.lower(policy, inter, obs, keys, beta)
            self.executables[size] = lowered.compile(compiler_options=self.compiler_options)
            self.compile_s[size] = time.perf_counter() - t0
        return self.executables[size]

    def __call__(self, policy, inter, obs, keys, beta, chunk: Optional[int] = None,
                 progress: Optional[Callable[[int], None]] = None):
        """Runs N trials (every input's leading axis) at β ``(S,)``; numpy outputs with a leading N.

        ``chunk`` trials per compiled call (default all N), rounded up to a multiple of the device
        count; the last chunk is padded by repeating its final trial and the padding dropped.
        ``progress(k)`` is called after each chunk with the trials it finished.
        """
        n = int(keys.shape[0])
        if n < 1:
            raise ValueError("a program call needs at least one trial")
        size = self.padded(min(chunk or n, n))
        outs = []
        for s in range(0, n, size):
            idx = np.minimum(np.arange(s, s + size), n - 1)
            args = self.place(policy, *(jax.tree.map(lambda a: jnp.asarray(a)[idx], x) for x in (inter, obs, keys)),
                              beta)
            outs.append(jax.device_get(self.compiled(*args)(*args)))
            if progress is not None:
                progress(min(size, n - s))
        return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)


_CACHE: "collections.OrderedDict[tuple, SteerProgram]" = collections.OrderedDict()


def cached_program(policy, method: str, **settings) -> SteerProgram:
    """The :class:`SteerProgram` of this policy configuration and these settings, built once.

    Keyed by the policy's type and configuration (not its weights, an argument of every call),
    the method and ``settings`` (``SteerProgram``'s keyword arguments; functions such as
    ``obs_fn`` and ``output`` by identity, so pass the same function object each time). The
    least recently used of more than :data:`MAX_CACHED` programs is dropped.
    """
    key = (type(policy), policy.config, method, tuple(sorted(settings.items(), key=lambda kv: kv[0])))
    try:
        hash(key)
    except TypeError:
        raise TypeError("cached_program's settings must be hashable (pass compiler_options=None, "
                        "or build a SteerProgram yourself)") from None
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    prog = _CACHE[key] = SteerProgram(policy, method, **settings)
    while len(_CACHE) > MAX_CACHED:
        _CACHE.popitem(last=False)
    return prog
