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
