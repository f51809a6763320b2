"""The README's usage example runs as written, on the shipped policy."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_usage_example_runs():
    block = re.search(r"## Using it\s+```python\n(.*?)```", README.read_text(), re.S).group(1)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)  # noqa: S102 -- our own README
    out = scope["out"]  # the last call: GD on a user objective
    assert out.actions.shape == (32, 63, 2) and np.all(np.isfinite(out.actions))
    assert np.all(np.asarray(out.info.finite))
