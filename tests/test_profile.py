"""experiments.profile_steer: HLO op counting and the trace reduction (device streams only)."""

import jax
import jax.numpy as jnp
import pytest

from experiments.profile_steer import hlo_op_counts, kernel_events, summarize

HLO = """
HloModule m

%body (p: (s32[], f32[8])) -> (s32[], f32[8]) {
  %p = (s32[], f32[8]) parameter(0)
  %fusion.1 = f32[8]{0} fusion(%gte), kind=kLoop, calls=%fused_computation
  ROOT %t = (s32[], f32[8]) tuple(%i, %fusion.1)
}

ENTRY %main (a: f32[8]) -> f32[8] {
  %a = f32[8]{0} parameter(0)
  %custom-call.3 = (f32[8]{0}, s8[0]{0}) custom-call(%a), custom_call_target="__cudnn$convForward"
  %while.2 = (s32[], f32[8]) while(%tuple), condition=%cond, body=%body
  ROOT %fusion.7 = f32[8]{0} fusion(%x), kind=kInput, calls=%fused_reduce
}
"""


def test_hlo_op_counts_counts_each_definition_once():
    assert hlo_op_counts(HLO) == {"fusion": 2, "custom-call": 1, "while": 1}


def test_hlo_op_counts_on_a_compiled_loop():
    def f(x):
        return jax.lax.fori_loop(0, 3, lambda i, y: jnp.sin(y) * 2.0 + y, x)

    counts = hlo_op_counts(jax.jit(f).lower(jnp.ones(16)).compile().as_text())
    assert counts.get("while", 0) >= 1 and counts.get("fusion", 0) >= 1


def _meta(kind, pid, name, tid=None):
    return {"ph": "M", "name": kind, "pid": pid, "tid": tid, "args": {"name": name}}


def _ev(pid, tid, name, dur):
    return {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": 0, "dur": dur}


def _trace():
    return {"traceEvents": [
        _meta("process_name", 1, "/host:CPU"), _meta("process_name", 2, "/device:GPU:0"),
        _meta("thread_name", 2, "Stream #7(Compute)", 10), _meta("thread_name", 2, "XLA Ops", 11),
        _ev(1, 1, "PjitFunction", 500.0),                     # host: dropped
        _ev(2, 10, "loop_add_fusion_3", 2.0), _ev(2, 10, "loop_add_fusion_12", 4.0),
        _ev(2, 10, "sm90_xmma_fprop", 10.0), _ev(2, 10, "sm90_xmma_fprop", 10.0),
        _ev(2, 11, "loop_add_fusion_3", 2.0),                 # derived XLA Ops line: dropped
        {"ph": "i", "pid": 2, "tid": 10, "name": "marker"},  # not a complete event
    ]}


def test_kernel_events_keeps_device_streams_only():
    names = [e["name"] for e in kernel_events(_trace())]
    assert names == ["loop_add_fusion_3", "loop_add_fusion_12", "sm90_xmma_fprop", "sm90_xmma_fprop"]


def test_summarize_per_call_and_groups_numbered_names():
    s = summarize(kernel_events(_trace()), calls=2)
    assert s["kernels_per_call"] == 2.0
    assert s["busy_ms_per_call"] == pytest.approx(13e-3)
    assert s["mean_kernel_us"] == pytest.approx(6.5)
    top = {r["name"]: r for r in s["top"]}
    assert top["sm#_xmma_fprop"]["ms_per_call"] == pytest.approx(10e-3)
    assert top["loop_add_fusion_#"]["count_per_call"] == 1.0  # fusion_3 and fusion_12 grouped
    assert s["top"][0]["name"] == "sm#_xmma_fprop"


def test_host_only_trace_has_no_kernels():
    t = {"traceEvents": [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
                         {"ph": "X", "pid": 1, "tid": 1, "name": "f", "ts": 0, "dur": 3.0}]}
    assert kernel_events(t) == [] and summarize([], calls=3)["kernels_per_call"] == 0


def test_main_writes_a_report_on_cpu(tmp_path):
    from experiments.profile_steer import main

    rep = main(["--policy", "maze2d_dp", "--method", "bi", "--runs", "1", "--out", str(tmp_path)])
    assert (tmp_path / "profile.json").exists()
    assert rep["batch"] == 32 and rep["wall_ms_median"] > 0
    assert rep["hlo_op_counts"].get("while", 0) >= 1  # the denoising loop stays one while
    if rep["platform"] == "cpu":
        assert rep["kernels_per_call"] == 0 and "idle_share" not in rep
