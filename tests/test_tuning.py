"""`fsdbench tune`: every grid setting trained at one budget and scored on the validation queries."""

import pandas as pd
import pytest

from fsdbench.errors import UserError
from fsdbench.evaluation.store import ResultStore
from fsdbench.registry import get_planner_class, planner_names
from fsdbench.tuning import MAX_SETTINGS, best_setting, grid_settings, planner_grid, tune


def test_every_tunable_planner_has_a_small_grid_of_settable_keys():
    """The same tuning effort for every planner: at most MAX_SETTINGS settings, each key one that
    `train --set` accepts (a field of the planner's model config or of TrainConfig)."""
    from dataclasses import fields

    from fsdbench.diffusion.training import TrainConfig

    tunable = [n for n in planner_names() if getattr(get_planner_class(n), "tuning_grid", None)
               and not getattr(get_planner_class(n), "model_of", None)]
    assert {"fsdmp", "mpd", "mpd-spline"} <= set(tunable)
    for name in tunable:
        cls = get_planner_class(name)
        keys = {f.name for f in fields(cls.settable_config)} | {f.name for f in fields(TrainConfig)}
        assert set(cls.tuning_grid) <= keys, name
        assert 1 < len(planner_grid(cls)) <= MAX_SETTINGS, name
    assert grid_settings({"width": (64, 128), "lr": (1e-3,)}) == [["lr=0.001", "width=64"], ["lr=0.001", "width=128"]]
    with pytest.raises(UserError, match="no tuning grid"):
        planner_grid(get_planner_class("mpd-retrain"))


def test_tune_trains_each_setting_at_one_budget_scores_it_on_validation_queries_and_resumes(
        smoke_simple2d, workdir, monkeypatch):
    _, root = smoke_simple2d
    (workdir / "datasets").mkdir(parents=True)
    (workdir / "datasets" / root.name).symlink_to(root)
    cls = get_planner_class("mpd-spline")
    monkeypatch.setattr(cls, "tuning_grid", {"lr": (1e-3,), "base": (8, 32)})
    out = tune("mpd-spline", "simple2d", "smoke", steps=5, queries=2, samples=4, progress=False)
    table = pd.read_csv(out)
    assert list(table.setting) == ["base=8 lr=0.001", "base=32 lr=0.001"]
    assert list(table.current) == [False, True]  # base 32 and lr 1e-3: what a plain `train` uses
    assert (table.steps == 5).all() and (table.queries == 2).all() and (table.samples == 4).all()
    assert table.valid.between(0, 1).all() and table.checkpoint_id.nunique() == 2
    assert (table.val_loss > 0).all()  # the training run's own validation loss, beside the score
    assert table.train_tflop[1] > table.train_tflop[0]  # the wider U-Net costs more per step
    for tag in table.tag:
        assert (workdir / "models" / "mpd-spline" / f"simple2d-{tag}" / "last.pt").exists()
    store = ResultStore(workdir / "store-val")
    rows = store.rows()
    assert len(rows) == 4 and set(rows.stream) == {"val"}
    again = pd.read_csv(tune("mpd-spline", "simple2d", "smoke", steps=5, queries=2, samples=4, progress=False))
    assert list(again.checkpoint_id) == list(table.checkpoint_id)  # nothing retrained
    assert store.rows().date.tolist() == rows.date.tolist()  # nothing re-evaluated


def test_best_setting_breaks_ties_towards_the_current_setting_then_the_grid_order():
    """A grid that cannot tell its settings apart changes nothing; otherwise the argmax, first in order."""
    def table(valid, current):
        return pd.DataFrame({"valid": valid, "current": current})
    assert best_setting(table([0.0, 0.0, 0.0], [False, False, True])) == 2
    assert best_setting(table([0.2, 0.3, 0.3], [True, False, False])) == 1
    assert best_setting(table([0.1, 0.3, 0.3], [False, False, True])) == 2
    assert best_setting(table([0.4, 0.3, 0.3], [False, False, True])) == 0
    # 357 of 400 valid samples both, summed in different orders: a tie, not the last bit's argmax
    assert best_setting(table([0.8924999999999998, 0.8925000000000001], [False, False])) == 0


@pytest.mark.parametrize("kw, message", [({}, "--steps S or --budget-tflop B"),
                                         ({"steps": 5, "budget_tflop": 1.0}, "--steps S or --budget-tflop B"),
                                         ({"steps": 0}, "must be positive")])
def test_tune_needs_exactly_one_positive_budget(kw, message):
    with pytest.raises(UserError, match=message):
        tune("fsdmp", "simple2d", "smoke", **kw)


@pytest.mark.parametrize("method", ["fsdmp", "fsdmp-cl", "mpd", "mpd-spline"])
def test_guidance_grid_is_the_same_protocol_about_each_planners_own_guidance(method):
    """Every guided planner gets the same 6 guidance settings, scaled from its own: weight x 1/3, 1, 3
    and guidance steps x 1, 2; its current setting is one of them."""
    from fsdbench.registry import get_env, make_planner

    planner = make_planner(method, get_env("dense2d"))
    grid = planner.guidance_grid()
    w, s = planner.guidance_keys
    now = planner.guide_values()
    assert len(grid) == MAX_SETTINGS and {w, s} == set().union(*grid)
    assert {w: float(now[w]), s: int(now[s])} in grid
    assert sorted({g[w] for g in grid}) == pytest.approx([now[w] / 3, now[w], now[w] * 3])
    assert sorted({g[s] for g in grid}) == [now[s], 2 * now[s]]
    chosen = make_planner(method, get_env("dense2d"), **planner.guide_options(grid[0])).guide_values()
    assert chosen[w] == grid[0][w] and chosen[s] == grid[0][s]


def test_tune_guidance_scores_each_setting_on_validation_queries_and_resumes(smoke_simple2d, workdir):
    from fsdbench.tuning import tune_guidance

    _, root = smoke_simple2d
    (workdir / "datasets").mkdir(parents=True)
    (workdir / "datasets" / root.name).symlink_to(root)
    get_planner_class("mpd-spline").train("simple2d", profile="smoke", steps=5, progress=False)
    out = tune_guidance("mpd-spline", "simple2d", "smoke", queries=1, samples=3, progress=False)
    table = pd.read_csv(out)
    assert len(table) == MAX_SETTINGS and table.current.sum() == 1 and table.settings_id.nunique() == MAX_SETTINGS
    assert (table.queries == 1).all() and table.valid.between(0, 1).all() and table.checkpoint_id.nunique() == 1
    stores = sorted((workdir / "tuning" / "guidance" / "mpd-spline-simple2d").iterdir())
    assert len(stores) == MAX_SETTINGS
    rows = ResultStore(stores[0]).rows()
    assert set(rows.stream) == {"val"} and set(rows.setting) == {"extra"} and set(rows.guided) == {True}
    assert set(rows.settings_id) == {stores[0].name} and stores[0].name in set(table.settings_id)
    dates = rows.date.tolist()
    pd.read_csv(tune_guidance("mpd-spline", "simple2d", "smoke", queries=1, samples=3, progress=False))
    assert ResultStore(stores[0]).rows().date.tolist() == dates  # nothing re-evaluated
    with pytest.raises(UserError, match="no guidance grid"):
        tune_guidance("gpmp", "simple2d", "smoke")


def test_tuned_guidance_is_a_planners_own_and_options_still_win(monkeypatch):
    """A planner's tuned guidance (per environment) sits over its defaults and under its options, and
    its `-cl` variant does not inherit it."""
    from fsdbench.registry import get_env, make_planner

    env = get_env("dense2d")
    for parent, variant, key in (("mpd", "mpd-cl", "w_collision"), ("fsdmp", "fsdmp-cl", "weight")):
        cls = get_planner_class(parent)
        default = make_planner(parent, env).guide_values()[key]
        monkeypatch.setattr(cls, "tuned_guidance", {"dense2d": {key: default * 3}})
        assert make_planner(parent, env).guide_values()[key] == default * 3
        assert make_planner(parent, get_env("simple2d")).guide_values()[key] != default * 3  # dense2d only
        assert make_planner(variant, env).guide_values()[key] == default
        chosen = make_planner(parent, env).guide_options({key: default / 3})
        assert make_planner(parent, env, **chosen).guide_values()[key] == default / 3
