"""Tests for itps_jax.program: the one compiled steering program over many trials."""

import jax
import numpy as np
import pytest

import itps_jax
from itps_jax.program import SteerProgram, actions_output, cached_program, stack_trials


def _inputs(policy, n):
    """n trials: Point interactions at different places, the shared start observed, split keys."""
    c = policy.config
    start = np.array([[1.0, 1.0]] * c.n_obs_steps, np.float32)
    inters = [itps_jax.prepare_interaction(policy, itps_jax.Point(np.array([1.0 + i, 2.0], np.float32)))
              for i in range(n)]
    obs = [{k: start for k in c.input_keys}] * n
    return stack_trials(inters), stack_trials(obs), jax.random.split(jax.random.key(0), n)


def test_chunks_are_padded_to_one_shape_and_give_each_trials_own_samples(dp_policy):
    prog = SteerProgram(dp_policy, "gd", batch_size=2, num_inference_steps=2, output=actions_output)
    inter, obs, keys = _inputs(dp_policy, 5)
    beta = prog.guide_ratios(None)
    whole = prog(dp_policy, inter, obs, keys, beta)
    assert whole.shape == (5, 2, dp_policy.config.n_action_steps, 2) and np.isfinite(whole).all()
    seen = []
    chunked = prog(dp_policy, inter, obs, keys, beta, chunk=2, progress=seen.append)
    assert seen == [2, 2, 1]                         # the last chunk of one trial, padded to two
    assert sorted(prog.executables) == [2, 5] and prog.traces == 2
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-5)
    # Each trial is the one-trial program's: trial 3 alone, with its own key.
    take = lambda t, i: jax.tree.map(lambda a: a[i:i + 1], t)  # noqa: E731
    alone = prog(dp_policy, take(inter, 3), take(obs, 3), keys[3:4], beta)
    np.testing.assert_allclose(alone[0], whole[3], rtol=1e-5, atol=1e-5)
    assert not np.allclose(whole[0], whole[3])     # other points, other samples


def test_beta_and_interactions_are_traced(dp_policy):
    prog = SteerProgram(dp_policy, "gd", batch_size=2, num_inference_steps=2, output=actions_output)
    inter, obs, keys = _inputs(dp_policy, 2)
    a = prog(dp_policy, inter, obs, keys, prog.guide_ratios(0.0))
    b = prog(dp_policy, inter, obs, keys, prog.guide_ratios(50.0))
    moved = _inputs(dp_policy, 3)
    c = prog(dp_policy, jax.tree.map(lambda x: x[1:], moved[0]), obs, keys, prog.guide_ratios(50.0))
    assert prog.traces == 1 and not np.allclose(a, b) and not np.allclose(b, c)
    # The scene's β is the default a caller passes: GD at 25 where the scene says so.
    assert prog.guide_ratios(None, {"gd": 25.0}).tolist() == [25.0, 25.0]
    assert prog.guide_ratios(None).tolist() == [itps_jax.DEFAULTS["gd_guide_ratio"]] * 2


def test_cached_program_is_one_per_configuration_and_setting(dp_policy, act_policy):
    one = cached_program(dp_policy, "ss", batch_size=2, num_inference_steps=2, output=actions_output)
    assert cached_program(dp_policy, "ss", batch_size=2, num_inference_steps=2, output=actions_output) is one
    assert cached_program(dp_policy, "ss", batch_size=4, num_inference_steps=2, output=actions_output) is not one
    assert cached_program(act_policy, "rs", batch_size=2, output=actions_output) is not one
    with pytest.raises(TypeError, match="hashable"):
        cached_program(dp_policy, "rs", batch_size=2, compiler_options={"xla_backend_optimization_level": 0})


def test_an_empty_call_is_refused(dp_policy):
    prog = SteerProgram(dp_policy, "rs", batch_size=2, num_inference_steps=2, output=actions_output)
    inter, obs, keys = _inputs(dp_policy, 1)
    empty = lambda t: jax.tree.map(lambda a: a[:0], t)  # noqa: E731
    with pytest.raises(ValueError, match="at least one trial"):
        prog(dp_policy, empty(inter), empty(obs), keys[:0], prog.guide_ratios(0.0))
