"""benchmarks.latency's command line (the timing itself belongs to GPU runs, not to tests)."""

import pytest


def test_unknown_unet_impl_is_refused_before_any_compile(capsys):
    from benchmarks import latency

    with pytest.raises(SystemExit):
        latency.main(["--impls", "reference,cudnn", "--dp", "none"])
    assert "unknown ['cudnn']" in capsys.readouterr().err
