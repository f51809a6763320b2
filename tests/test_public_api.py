"""The public import surface stays deliberate."""

import itps_jax


def test_all_names_exist_and_are_documented():
    for name in itps_jax.__all__:
        obj = getattr(itps_jax, name)
        assert obj.__doc__, name


def test_surface_is_small():
    assert set(itps_jax.__all__) == {
        "ACTConfig", "ACTPolicy", "DEFAULTS", "DiffusionConfig", "DiffusionPolicy", "METHODS", "Nudge", "Point",
        "Sketch", "SteerInfo", "SteerOutput", "build_steer", "held_obs_fn", "load_pretrained", "objectives",
        "prepare_interaction",
        "samplers", "save_pretrained", "schedules", "shipped_policies", "steer",
    }


def test_no_module_imports_another_modules_private_names():
    # Across the library, the scenes and the benchmarks: shared code has a public name.
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    ours = ("itps_jax", "envs", "benchmarks")
    offences = []
    for path in sorted(p for d in ("src/itps_jax", "envs", "benchmarks") for p in (root / d).rglob("*.py")):
        tree = ast.parse(path.read_text())
        modules = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in ours:
                offences += [f"{path.name}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
                modules |= {a.asname or a.name for a in node.names}
            elif isinstance(node, ast.Import):
                modules |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name.split(".")[0] in ours}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and isinstance(node.value, ast.Name) and node.value.id in modules):
                offences.append(f"{path.name}: {node.value.id}.{node.attr}")
    assert offences == []
