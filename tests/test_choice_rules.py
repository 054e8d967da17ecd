import pytest

from anysafe_trl.pipeline.cli import recipe_config
from benchmarks.franka_choices import choose
from benchmarks.training_choices import choose as training_choose
from benchmarks.training_choices import recipes, run_folder
from recipes.dubins.config import PRESETS


def figure(success, negative):
    return {"success_rate": success, "negative_steps_filtered": negative}


def test_the_margin_within_one_sweep_of_the_best_that_filters_least_is_chosen():
    figures = {0.0: figure(0.5, 0.01), 0.05: figure(0.8, 0.2), 0.1: figure(0.8 + 1 / 30, 0.5)}
    assert choose(figures, sweeps=30) == 0.05
    figures[0.05] = figure(0.8 - 1 / 30, 0.2)  # two sweeps short of the best: not eligible
    assert choose(figures, sweeps=30) == 0.1


@pytest.mark.parametrize("tie", [0.2, 0.2004])
def test_a_tie_to_three_decimals_goes_to_the_smaller_margin(tie):
    assert choose({0.1: figure(0.9, 0.2), 0.05: figure(0.9, tie)}, sweeps=30) == 0.05


def dubins_figure(steps, safe=0.99, hard=0.97, accuracy=0.96):
    return {
        "intervention_rate": steps,
        "safe_rate": safe,
        "hard_safe_rate": hard,
        "balanced_accuracy": accuracy,
    }


def dubins_choice(figures):
    rule = recipes(target=0.95)["dubins"]
    return training_choose(figures, rule.qualify(figures), rule.restriction)


def test_the_training_value_that_filters_least_among_the_safe_ones_is_chosen():
    figures = {
        "2": dubins_figure(0.05, hard=0.94),  # loses hard starts: does not qualify
        "4": dubins_figure(0.07),
        "8": dubins_figure(0.06, accuracy=0.949),  # a blurred grid: does not qualify
    }
    assert dubins_choice(figures) == "4"
    figures["8"] = dubins_figure(0.06)
    assert dubins_choice(figures) == "8"


def test_a_training_tie_goes_to_the_cheaper_value_and_none_qualifying_gives_none():
    assert dubins_choice({"2": dubins_figure(0.0704), "4": dubins_figure(0.0699)}) == "2"
    assert dubins_choice({"2": dubins_figure(0.07, safe=0.9)}) is None


def test_the_franka_training_rule_is_the_one_sweep_rule_of_the_runtime_choices():
    rule = recipes(target=0.95)["franka_sweep"]
    figures = {
        "1250": {"success_rate": 0.9, "negative_steps_filtered": 0.1, "sweeps": 30},
        "2500": {"success_rate": 0.9 + 1 / 30, "negative_steps_filtered": 0.3, "sweeps": 30},
        "3750": {"success_rate": 0.9 + 2 / 30, "negative_steps_filtered": 0.5, "sweeps": 30},
    }
    assert training_choose(figures, rule.qualify(figures), rule.restriction) == "2500"


def test_only_the_presets_own_value_reuses_the_default_run(tmp_path):
    default = recipe_config(PRESETS, ["quick", "--run-dir", str(tmp_path / "default")])
    same = recipe_config(PRESETS, ["quick", "--run-dir", "x", "--filter.horizon", "2"])
    other = recipe_config(PRESETS, ["quick", "--run-dir", "x", "--filter.horizon", "8"])
    assert run_folder(tmp_path, "filter-horizon", "2", same, default) == tmp_path / "default"
    assert run_folder(tmp_path, "filter-horizon", "8", other, default) == (
        tmp_path / "filter-horizon-8"
    )


def test_every_setting_value_parses_and_the_defaults_are_among_them():
    for name, rule in recipes(target=0.95).items():
        default = recipe_config(rule.presets, ["quick", "--run-dir", "x"])
        for setting, values in rule.settings.items():
            configs = [
                recipe_config(rule.presets, ["quick", "--run-dir", "x", *options])
                for options in values.values()
            ]
            assert default in configs, f"{name} {setting}: the preset's value is not tried"


def test_a_runs_figures_are_kept_until_its_filter_or_its_settings_change(tmp_path):
    import dataclasses

    from benchmarks.training_choices import RecipeChoices, measured

    @dataclasses.dataclass(frozen=True)
    class Config:
        run_dir: str
        threads: int = 1

    calls = []
    recipe = RecipeChoices(
        presets={},
        settings={},
        stages=(),
        finished="filters/anysafe.pt",
        measure=lambda config: calls.append(config) or {"intervention_rate": 0.07},
        qualify=lambda figures: list(figures),
        restriction="intervention_rate",
        columns={},
    )
    (tmp_path / "filters").mkdir()
    (tmp_path / "filters" / "anysafe.pt").write_bytes(b"trained")
    config = Config(str(tmp_path))
    assert measured(recipe, config) == measured(recipe, config) == {"intervention_rate": 0.07}
    assert len(calls) == 1  # the second call read the kept figures
    (tmp_path / "filters" / "anysafe.pt").write_bytes(b"trained again")
    measured(recipe, config)
    measured(recipe, Config(str(tmp_path), threads=2))
    assert len(calls) == 3
