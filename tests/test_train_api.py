"""The trainer package's public surface: the names callers import, the CLI entry, no private
imports across its modules."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import itps_jax.train as T

PACKAGE = Path(T.__file__).parent
# Names other code (tests, benchmarks, scripts) imported from the single-module trainer.
PREVIOUS = ["TrainConfig", "train", "main", "dp_config", "act_config", "load_demos", "window_lengths",
            "window_starts", "gather_windows", "compute_stats", "lr_at", "ema_decay", "save_checkpoint",
            "load_checkpoint", "checkpoint_template", "ParamLayout", "param_layout", "init_state",
            "state_to_tree", "state_from_tree", "make_optimizer", "dp_loss", "act_loss", "plot_losses",
            "build_parser", "config_from_args"]


def test_all_names_exist_and_previous_names_stay():
    assert len(set(T.__all__)) == len(T.__all__)
    for name in T.__all__:
        assert getattr(T, name) is not None, name
    assert set(PREVIOUS) <= set(T.__all__)
    assert not [n for n in T.__all__ if n.startswith("_")]


def test_no_module_imports_another_modules_private_names():
    offences = []
    for path in sorted(PACKAGE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                offences += [f"{path.name}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                if isinstance(node.value, ast.Name) and node.value.id not in ("self", "cls"):
                    offences.append(f"{path.name}: {node.value.id}.{node.attr}")
    assert offences == []


def test_python_dash_m_entry_point():
    proc = subprocess.run([sys.executable, "-m", "itps_jax.train", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    for flag in ("--policy", "--data", "--out", "--resume", "--overwrite", "--compile-cache", "--init-from"):
        assert flag in proc.stdout
