"""The `fastest` preset (issue 15): `fast`'s learning on both cores, and the time-to-solve bench that times it."""

from __future__ import annotations

from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import PRESETS, get_preset, preset_names
from ppo_core.envs.factory import check_config


def test_fastest_is_listed_after_fast_and_uses_both_cores() -> None:
    names = preset_names()
    assert names.index("fastest") == names.index("fast") + 1
    fastest = get_preset("fastest")
    assert fastest.workers == 2
    assert fastest.vector_mode == "sync" and fastest.num_envs % 2 == 0  # what workers=2 needs
    assert fastest.env_id == "LunarLanderContinuous-v3"
    assert fastest.validate() is fastest
    assert check_config(fastest).obs_dim == 8


def test_fastest_is_fast_on_two_cores_with_a_wider_critic_and_smaller_minibatches_over_fewer_epochs() -> None:
    fast, fastest = get_preset("fast").to_dict(), get_preset("fastest").to_dict()
    changed = {key: (fast[key], fastest[key]) for key in fast if fast[key] != fastest[key]}
    assert changed == {"workers": (1, 2), "num_minibatches": (8, 16), "update_epochs": (10, 5),
                       "critic_layers": (None, "128,128")}
    # the same number of gradient steps per rollout as fast (what keeps an update's cost at fast's)
    assert fastest["num_minibatches"] * fastest["update_epochs"] == fast["num_minibatches"] * fast["update_epochs"]


def test_fastest_round_trips_and_is_a_copy() -> None:
    fastest = get_preset("fastest")
    assert PPOConfig.from_dict(fastest.to_dict()) == fastest
    fastest.workers = 1
    assert PRESETS["fastest"].workers == 2


def test_time_to_solve_table_reports_worst_and_end_of_budget() -> None:
    from bench.time_to_solve import markdown, preset_workers

    assert preset_workers("fastest", []) == 2
    assert preset_workers("fast", []) == 1
    assert preset_workers("fastest", ["workers=1"]) == 1
    assert preset_workers("sb3", []) == 1

    def row(impl: str, seed: int, steps: int | None, secs: float | None, end: float | None) -> dict:
        trace = [{"mean_return": 210.0}] if steps else [{"mean_return": 150.0}]
        result = {"impl": impl, "seed": seed, "cap": 425_984, "solved": steps is not None,
                  "steps_to_solve": steps, "seconds_to_solve": secs, "cpu_seconds_to_solve": secs, "trace": trace}
        if end is not None:
            result["end_of_budget"] = {"global_step": 655_360, "train_seconds": 40.0, "mean_return": end,
                                       "std_return": 20.0, "solved": end >= 200}
        return result

    payload = {"results": [row("fastest", 0, 98_304, 6.0, 250.0), row("fastest", 1, 131_072, 8.0, 190.0),
                           row("fastest", 2, 163_840, 10.0, 260.0), row("sb3", 0, 327_680, 200.0, None),
                           row("sb3", 1, 458_752, 300.0, None), row("sb3", 2, None, None, None)]}
    text = markdown(payload)
    assert "| fastest | 1 | yes | 131,072 | 8.0 | 8.0 | 1 | 210.0 | 655,360 | 190.0 |" in text
    assert "| fastest | 0 | yes | 98,304 | 6.0 | 6.0 | 1 | 210.0 | 655,360 | 250.0 (>= 200) |" in text
    assert "| fastest | 3/3 | 131,072 | 98,304-163,840 | 8.0 | 10.0 | 6.0-10.0 | 8.0 | 2/3 |" in text
    assert "| sb3 | 2/3 | 458,752 |" in text and "| sb3 | 2 | no | > 425,984 | - |" in text
    assert "Ratio SB3 / fastest (medians): wall-clock **37.50x**" in text
