"""`fsdbench tune`: every grid setting trained at one budget and scored on the validation queries."""

import pandas as pd
import pytest

from fsdbench.errors import UserError
from fsdbench.evaluation.store import ResultStore
from fsdbench.registry import get_planner_class, planner_names
from fsdbench.tuning import MAX_SETTINGS, grid_settings, planner_grid, tune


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
    monkeypatch.setattr(cls, "tuning_grid", {"lr": (1e-3,), "base": (8, 16)})
    out = tune("mpd-spline", "simple2d", "smoke", steps=5, queries=2, samples=4, progress=False)
    table = pd.read_csv(out)
    assert list(table.setting) == ["base=8 lr=0.001", "base=16 lr=0.001"]
    assert (table.steps == 5).all() and (table.queries == 2).all() and (table.samples == 4).all()
    assert table.valid.between(0, 1).all() and table.checkpoint_id.nunique() == 2
    assert table.train_tflop[1] > table.train_tflop[0]  # the wider U-Net costs more per step
    for tag in table.tag:
        assert (workdir / "models" / "mpd-spline" / f"simple2d-{tag}" / "last.pt").exists()
    store = ResultStore(workdir / "store-val")
    rows = store.rows()
    assert len(rows) == 4 and set(rows.stream) == {"val"}
    again = pd.read_csv(tune("mpd-spline", "simple2d", "smoke", steps=5, queries=2, samples=4, progress=False))
    assert list(again.checkpoint_id) == list(table.checkpoint_id)  # nothing retrained
    assert store.rows().date.tolist() == rows.date.tolist()  # nothing re-evaluated


@pytest.mark.parametrize("kw, message", [({}, "--steps S or --budget-tflop B"),
                                         ({"steps": 5, "budget_tflop": 1.0}, "--steps S or --budget-tflop B"),
                                         ({"steps": 0}, "must be positive")])
def test_tune_needs_exactly_one_positive_budget(kw, message):
    with pytest.raises(UserError, match=message):
        tune("fsdmp", "simple2d", "smoke", **kw)
