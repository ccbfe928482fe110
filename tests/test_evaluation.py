"""Evaluation: query sets, store resume, tables, one checker."""

import io

import numpy as np
import pandas as pd
import pytest

from fsdbench.errors import UserError
from fsdbench.evaluation import queries
from fsdbench.evaluation.runner import EvalSpec, run
from fsdbench.evaluation.store import ResultStore
from fsdbench.evaluation.tables import aggregate, endpoint_clearance_split, render, select_queries
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.registry import get_env, get_planner_class


def test_query_sets_fixed_and_valid(workdir):
    env = get_env("dense2d")
    s1, g1 = queries.load(env, "eval", 10)
    s2, g2 = queries.generate(env, "eval", 10)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(g1, g2)
    sv, _ = queries.load(env, "val", 10)
    assert not np.allclose(sv, s1)
    ch = ValidityChecker(env, "extra", margin=env.robot.dataset_cutoff)
    assert ch.configs_valid(s1).all() and ch.configs_valid(g1).all()
    assert (np.linalg.norm(s1 - g1, axis=1) > env.robot.start_goal_threshold).all()


def _clearance_numpy(env, setting: str, points: np.ndarray) -> np.ndarray:
    """Distance of 2D points beyond the robot radius to the nearest obstacle or workspace face,
    written out again in numpy (an independent check of the checker's margin rule)."""
    arr = env.obstacles(setting).arrays()
    d = np.full(len(points), np.inf)
    if len(arr["sphere_r"]):
        d = np.minimum(d, (np.linalg.norm(points[:, None] - arr["sphere_c"][None], axis=-1) - arr["sphere_r"]).min(1))
    if len(arr["box_h"]):
        q = np.abs(points[:, None] - arr["box_c"][None]) - arr["box_h"][None]
        box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        d = np.minimum(d, box.min(1))
    lo, hi = env.workspace_arrays()
    d = np.minimum(d, np.minimum(points - lo, hi - points).min(1))
    return d - env.robot.sphere_radii[0]


def test_reference_query_set_is_the_stream_filtered_at_the_inference_cutoff(workdir):
    """The reference set keeps exactly the stream's queries whose endpoints clear 0.05 beyond the
    radius in the setting, by stream index, in order; the dataset set is the stream itself."""
    env = get_env("simple2d")
    starts, goals = queries.load(env, "eval", 120)
    for setting in ("train", "extra"):
        index, s, g = queries.select(env, setting, 30, "reference")
        clear = np.minimum(_clearance_numpy(env, setting, starts), _clearance_numpy(env, setting, goals))
        expected = np.flatnonzero(clear > env.robot.inference_cutoff)[:30]
        np.testing.assert_array_equal(index, expected)
        np.testing.assert_array_equal(s, starts[index])
        np.testing.assert_array_equal(g, goals[index])
        assert 5 < index[-1] - 29  # some stream queries (near an obstacle) are left out
    index, s, _ = queries.select(env, "train", 10, "dataset")
    np.testing.assert_array_equal(index, np.arange(10))
    np.testing.assert_array_equal(s, starts[:10])
    # a set longer than the cached stream extends it, and the stream's prefix does not change
    index, s, _ = queries.select(env, "extra", 100, "reference")
    assert index[-1] >= 120 and np.array_equal(queries.load(env, "eval", 120)[0], starts)
    with pytest.raises(UserError, match="unknown query set"):
        queries.select(env, "train", 3, "near")


def test_tables_keep_the_rows_of_the_query_set(workdir):
    from fsdbench.evaluation.tables import select_queries

    rows = pd.DataFrame({"env": "simple2d", "method": "fsdmp", "setting": ["train"] * 40 + ["extra"] * 40,
                         "N": 64, "query": list(range(40)) * 2, "valid": 1.0})
    kept = select_queries(rows, "reference")
    for setting in ("train", "extra"):
        expected = queries.set_indices(get_env("simple2d"), setting, 40)
        assert kept[kept.setting == setting]["query"].tolist() == expected.tolist()
    first = select_queries(rows, "reference", queries=5)
    assert (first.groupby("setting").size() == 5).all()
    assert len(select_queries(rows, "dataset", queries=5)) == 10


def test_eval_runs_the_reference_set_by_stream_index(workdir, tmp_path):
    store = ResultStore(tmp_path / "s")
    run(_spec(queries=3, Ns=[64]), store, progress=False)
    rows = store.rows()
    env = get_env("simple2d")
    for setting in ("train", "extra"):
        index, _, _ = queries.select(env, setting, 3)
        assert sorted(rows[rows.setting == setting]["query"]) == index.tolist()


def _spec(**kw):
    base = dict(envs=["simple2d"], methods=["linear"], settings=["train", "extra"], Ns=[64, 1024], queries=4,
                samples=2)
    base.update(kw)
    return EvalSpec(**base)


def test_eval_resume_and_idempotence(workdir, tmp_path):
    a = ResultStore(tmp_path / "a")
    run(_spec(), a, progress=False)
    b = ResultStore(tmp_path / "b")
    run(_spec(queries=2), b, progress=False)  # "interrupted" after two queries
    out = run(_spec(), b, progress=False)
    assert out["skipped"] == 2 * 2 * 2
    again = run(_spec(), b, progress=False)
    assert again["written"] == 0
    cols = ["env", "setting", "method", "N", "query", "valid", "success", "n_valid"]
    ra = a.rows().sort_values(cols[:5])[cols].reset_index(drop=True)
    rb = b.rows().sort_values(cols[:5])[cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(ra, rb)


def test_eval_extends_a_released_cell_with_the_rows_of_its_csv(workdir, tmp_path):
    """--reuse copies a per-query CSV's rows of the same run and evaluates only the other queries: the
    store equals a fresh evaluation's; rows made with another sample count or checker are evaluated
    again."""
    released = ResultStore(tmp_path / "released")
    run(_spec(queries=2), released, progress=False)
    csv = tmp_path / "per_query.csv"
    released.merge_into(csv)
    fresh = ResultStore(tmp_path / "fresh")
    run(_spec(), fresh, progress=False)
    extended = ResultStore(tmp_path / "extended")
    out = run(_spec(reuse=str(csv)), extended, progress=False)
    assert out["reused"] == 2 * 2 * 2 and out["written"] == 2 * 2 * 2 and out["skipped"] == 0
    cols = ["env", "setting", "method", "N", "query", "samples", "valid", "success", "n_valid", "path_length_mean"]
    pd.testing.assert_frame_equal(fresh.rows().sort_values(cols[:5])[cols].reset_index(drop=True),
                                  extended.rows().sort_values(cols[:5])[cols].reset_index(drop=True))
    for other in (dict(samples=3), dict(checker="mpd")):
        out = run(_spec(reuse=str(csv), **other), ResultStore(tmp_path / str(other)), progress=False)
        assert out["reused"] == 0 and out["written"] == 4 * 2 * 2


def test_shards_merge_to_unsharded(workdir, tmp_path):
    full = ResultStore(tmp_path / "full")
    run(_spec(settings=["train"], Ns=[64]), full, progress=False)
    merged = ResultStore(tmp_path / "merged")
    for i in (1, 2):
        run(_spec(settings=["train"], Ns=[64], shard=(i, 2)), merged, progress=False)
    t1 = render(full.rows(), "benchmark", "csv")
    t2 = render(merged.rows(), "benchmark", "csv")
    assert t1 == t2


def _row(method, N, query, valid):
    return dict(env="simple2d", setting="train", method=method, N=N, query=query, valid=valid, success=1.0)


def test_merge_into_replaces_whole_cells_and_keeps_the_others(tmp_path):
    """`fsdbench merge`: a cell (env, setting, method, N) of the store replaces all of that cell's
    rows in the CSV, even the queries the store lacks; other cells stay as they were."""
    csv = tmp_path / "per_query.csv"
    pd.DataFrame([_row("a", 64, q, 0.1) for q in range(3)] + [_row("a", 1024, 0, 0.2), _row("b", 64, 0, 0.3)]
                 ).to_csv(csv, index=False)
    store = ResultStore(tmp_path / "s")
    for q in range(2):
        store.write(_row("a", 64, q, 0.9))
    store.write(_row("c", 64, 0, 0.5))
    assert store.merge_into(csv) == (3, 5)
    df = pd.read_csv(csv).set_index(["method", "N", "query"]).valid
    assert df.to_dict() == {("a", 64, 0): 0.9, ("a", 64, 1): 0.9, ("a", 1024, 0): 0.2,
                            ("b", 64, 0): 0.3, ("c", 64, 0): 0.5}
    assert store.merge_into(csv) == (3, 5)  # idempotent
    with pytest.raises(UserError, match="empty"):
        ResultStore(tmp_path / "empty").merge_into(csv)


def test_merge_refuses_a_cell_an_evaluation_has_not_finished(workdir, tmp_path):
    """A stopped (or still running) eval leaves its cell marked; merging it would replace the CSV's
    whole cell with part of one, so merge refuses until the same eval has finished it."""
    csv = tmp_path / "per_query.csv"
    store = ResultStore(tmp_path / "s")
    marker = store.begin_cell("simple2d", "train", "a", 64, [0, 1, 2])
    store.write(_row("a", 64, 0, 0.9))
    assert store.incomplete_cells() == {"simple2d/train/a/N64": 2}
    with pytest.raises(UserError, match="simple2d/train/a/N64 .* incomplete: 2 queries"):
        store.merge_into(csv)
    assert not csv.exists()
    for q in (1, 2):
        store.write(_row("a", 64, q, 0.9))
    assert store.incomplete_cells() == {}
    assert store.merge_into(csv) == (0, 3)
    store.end_cell(marker)
    marker.write_text("{")  # a marker cut short: the cell cannot be shown complete
    assert store.incomplete_cells() == {"simple2d/train/a/N64": None}
    with pytest.raises(UserError, match="N64 .* incomplete: an unreadable pending marker"):
        store.merge_into(csv)
    marker.unlink()

    stopped = ResultStore(tmp_path / "stopped")
    write, calls = stopped.write, []

    def write_then_stop(row):
        calls.append(row)
        if len(calls) == 2:
            raise KeyboardInterrupt
        write(row)

    stopped.write = write_then_stop
    spec = _spec(settings=["train"], Ns=[64])
    with pytest.raises(KeyboardInterrupt):
        run(spec, stopped, progress=False)
    with pytest.raises(UserError, match="linear/N64 .* incomplete: 3 queries"):
        stopped.merge_into(csv)
    stopped.write = write
    run(spec, stopped, progress=False)  # the same eval finishes the cell and leaves no marker behind
    assert not list(stopped.root.rglob("pending-*.json"))
    assert stopped.merge_into(csv) == (0, 7)


def test_eval_uses_the_one_checker(workdir, tmp_path):
    """A query whose straight line `fsdbench check` calls invalid is counted invalid by eval."""
    env = get_env("simple2d")
    s, g = queries.load(env, "eval", 6)
    store = ResultStore(tmp_path / "s")
    run(_spec(settings=["train"], Ns=[64], queries=6), store, progress=False)
    rows = store.rows().sort_values("query")
    for q, row in zip(range(6), rows.itertuples(), strict=True):
        line = np.linspace(s[q], g[q], 64)
        assert bool(ValidityChecker(env, "train").check(line).valid[0]) == (row.valid == 1.0)


def _hand_rows():
    recs = []
    for q in range(10):
        for method, N, valid in (("fsdmp", 64, 0.9), ("fsdmp", 1024, 0.8), ("mpd", 64, 1.0)):
            recs.append(dict(env="simple2d", setting="train", method=method, N=N, query=q,
                             success=float(q < 9 or method != "fsdmp"), valid=valid, samples=10,
                             plan_seconds=0.1))
    return pd.DataFrame(recs)


def test_models_note_marks_cells_whose_model_is_not_shipped():
    """The note under Table I names each cell's model and says where results/models lacks it."""
    from fsdbench.shipped import shipped_ids

    shipped = next(ck for ck, m in shipped_ids().items() if m["env"] == "simple2d" and m["method"] == "fsdmp")
    rows = _hand_rows().assign(checkpoint_id="0123456789abcdef", checkpoint_step=100)
    rows.loc[rows.method == "fsdmp", "checkpoint_id"] = shipped
    md = render(rows, "benchmark", "md")
    note = {line.split(" | ")[1]: line.split(" | ")[-1].rstrip(" |") for line in md.splitlines()
            if line.startswith("| Simple2D | ") and " × " in line}
    assert note == {"FSD-MP": shipped, "MPD": "0123456789abcdef (not shipped)"}
    # a row whose cells come from two models gives each model's steps in the order of the ids
    mixed = rows.copy()
    retrained = (mixed.method == "fsdmp") & (mixed.N == 1024)
    mixed.loc[retrained, ["checkpoint_id", "checkpoint_step"]] = ["ffffffffffffffff", 30000]
    line = next(x for x in render(mixed, "benchmark", "md").splitlines()
                if x.startswith("| Simple2D | FSD-MP | ") and " × " in x)
    ids, steps = line.split(" | ")[-1], line.split(" | ")[3]
    assert ids.index(shipped) < ids.index("ffffffffffffffff") and steps == "100, 30,000"


def test_compare_table_puts_each_cell_next_to_the_paper():
    from fsdbench.evaluation.tables import compare_table

    df = compare_table(aggregate(_hand_rows()))
    assert len(df) == 3 and df["queries × samples"].eq("10 × 10").all()
    line = df[(df.method == "FSD-MP") & (df.N == 64)].iloc[0]
    # paper-table1.csv: simple2d FSD-MP train N=64 is 100 / 99.9
    assert line["success (ours / paper)"] == "90 / 100" and line["Δ valid"] == f"{90.0 - 99.9:+.1f}"
    assert line["valid, ours [95 % CI] / paper"].startswith("90.0 [") and line["setting"] == "train (prior)"


def _block(md: str, title: str) -> list[str]:
    """The table lines of one block (`#### title`) of a rendered Markdown table."""
    lines = md.splitlines()[md.splitlines().index(f"#### {title}") + 2:]
    table = lines[:next((i for i, line in enumerate(lines) if not line.startswith("|")), len(lines))]
    return table[2:]  # less the header and the separator


def test_default_tables_hold_the_paper_methods_and_probes_only_on_request():
    """Table I's main block has exactly the paper's five methods per environment; another
    registered planner (fsdmp-cl) has a block of its own; a probe model (`fsdmp@tag`) or an old
    `@set-...` label appears only with include_probes, in a third block, and is never dropped."""
    from fsdbench.evaluation.tables import BENCH_METHODS, ENV_TITLES, METHOD_TITLES, probe_rows

    recs = [dict(env="simple2d", setting="train", method=m, N=64, query=q, success=1.0, valid=v, samples=10,
                 plan_seconds=0.1)
            for q in range(4) for m, v in (("fsdmp", 0.9), ("fsdmp-cl", 0.95), ("fsdmp@width128", 0.5),
                                          ("fsdmp@set-collision_loss0-width64", 0.4), ("fsdmp-fno", 0.3))]
    rows = pd.DataFrame(recs)
    md = render(rows, "benchmark", "md")
    paper = _block(md, "The paper's methods")
    assert len(paper) == len(ENV_TITLES) * len(BENCH_METHODS)
    for env in ENV_TITLES.values():
        assert [line.split(" | ")[1] for line in paper if line.startswith(f"| {env} |")] == \
            [METHOD_TITLES[m] for m in BENCH_METHODS]
    assert [line.split(" | ")[1] for line in _block(md, "Beyond the paper")] == ["FSD-MP-CL"]
    assert "width128" not in md and "set-collision" not in md and "FNO" not in md  # FNO is Table II's
    shown = render(rows, "benchmark", "md", include_probes=True)
    probes = _block(shown, "Probe models (not part of the benchmark)")
    assert sorted(line.split(" | ")[1] for line in probes) == ["fsdmp@set-collision_loss0-width64", "fsdmp@width128"]
    assert set(probe_rows(rows).method) == {"fsdmp@width128", "fsdmp@set-collision_loss0-width64"}
    csv = pd.read_csv(io.StringIO(render(rows, "benchmark", "csv")))
    assert set(csv.method) == {"fsdmp", "fsdmp-cl"} and set(csv.block) == {"paper", "extension"}
    with_probes = pd.read_csv(io.StringIO(render(rows, "benchmark", "csv", include_probes=True)))
    assert set(with_probes.method) == {"fsdmp", "fsdmp-cl", "fsdmp@width128", "fsdmp@set-collision_loss0-width64"}


def test_tables_from_hand_made_store():
    rows = _hand_rows()
    agg = aggregate(rows)
    f = agg[(agg.method == "fsdmp") & (agg.N == 64)].iloc[0]
    assert abs(f.valid - 90.0) < 1e-9 and abs(f.success - 90.0) < 1e-9
    assert f.success_lo < 90.0 < f.success_hi
    md = render(rows, "benchmark", "md", vs_paper=False)
    fsd = next(line for line in md.splitlines() if line.startswith("| Simple2D | FSD-MP |")).split(" | ")
    assert [c.split(" [")[0] for c in fsd[2:6]] == ["90.0", "90.0", "90.0", "80.0"]
    assert fsd[3] == f"90.0 [{f.valid_lo:.1f}, {f.valid_hi:.1f}]"  # ours [95 % interval]
    assert "| Simple2D | MPD | 100.0 [" in md and "| -- | -- |" in md  # MPD does not apply at N=1024
    assert "n/r" in md  # cells without runs are marked
    vs = render(rows, "benchmark", "md")  # the paper's figure and the difference by default
    assert f"90.0 [{f.valid_lo:.1f}, {f.valid_hi:.1f}] (99.9, -9.9)" in vs
    assert "| Simple2D | FSD-MP | 10 × 10 |" in vs  # each cell's queries × samples and model
    tex = render(rows, "all", "latex")
    assert tex.count(r"\toprule") == tex.count(r"\bottomrule") == tex.count(r"\midrule") == 2
    assert tex.count(r"\begin{tabular}") == tex.count(r"\end{tabular}") == 2
    csv = pd.read_csv(io.StringIO(render(rows, "benchmark", "csv")))
    line = csv[(csv.method == "fsdmp") & (csv.N == 64)].iloc[0]
    assert (line.valid, line.paper_valid, line.queries, line.samples) == (90.0, 99.9, 10, 100)
    # only the first 9 queries: fsdmp's one failing query (q = 9) drops out of the success rate
    nine = render(rows, "benchmark", "md", queries=9, vs_paper=False)
    assert next(line for line in nine.splitlines() if line.startswith("| Simple2D | FSD-MP |")).split(" | ")[2] \
        .startswith("100.0 [")


def test_reproduce_smoke_end_to_end_then_table_finds_its_store(workdir, tmp_path):
    """A smoke `reproduce` on simple2d (one learned planner and the straight line, for time): dataset, training,
    evaluation, tables with the paper's layout, figures; then `fsdbench table` with no --store
    reads that run's store and says so: its Table I lists the paper's five methods in every
    environment, and its CSV has the rows of the planners that ran."""
    from rich.console import Console
    from typer.testing import CliRunner

    from fsdbench import reproduce
    from fsdbench.cli import app
    from fsdbench.evaluation.tables import BENCH_METHODS, ENV_TITLES, METHOD_TITLES

    out = tmp_path / "results"
    reproduce.run("smoke", ["simple2d"], out, Console(quiet=True), methods=["fsdmp", "linear"], workers=2)
    md = (out / "table_benchmark.md").read_text()
    header = [line for line in md.splitlines() if line.startswith("| Env |")][0]
    for col in ("Train N=64 Succ.", "Train N=64 Valid", "Train N=1024 Valid", "Extra N=64 Succ.", "Extra N=1024 Valid"):
        assert col in header
    for env in ENV_TITLES.values():
        for m in BENCH_METHODS:
            assert f"| {env} | {METHOD_TITLES[m]} |" in md
    rows = pd.read_csv(out / "per_query.csv")
    assert set(rows.method) == {"fsdmp", "linear"}
    home = workdir / "reproduce" / "smoke"
    assert (home / "README.md").read_text().count("fsdbench ") >= 3
    assert (out / "figures" / "cross_resolution_simple2d.png").stat().st_size > 0
    csv = tmp_path / "table.csv"
    res = CliRunner().invoke(app, ["table", "--which", "benchmark", "--format", "csv", "--out", str(csv)])
    assert res.exit_code == 0, res.output
    assert f"store: {(home / 'store').resolve()}" in res.output
    table = pd.read_csv(csv)
    assert set(table[table.env == "simple2d"].method) == {"fsdmp", "linear"}
    again = CliRunner().invoke(app, ["table", "--which", "benchmark", "--profile", "smoke"])
    assert again.exit_code == 0 and f"store: {(home / 'store').resolve()}" in again.output
    for m in BENCH_METHODS:
        assert f"| Simple2D | {METHOD_TITLES[m]} |" in again.output

def test_rows_of_another_checkpoint_are_redone(tmp_path):
    """A retrained model's evaluation must not reuse rows produced by the previous checkpoint."""
    store = ResultStore(tmp_path / "s")
    key = ("simple2d", "train", "fsdmp", 64, 0)
    store.write(dict(zip(("env", "setting", "method", "N", "query"), key, strict=True), checkpoint_id="aaaa",
                     valid=1.0))
    assert store.has(*key, checkpoint="aaaa")
    assert not store.has(*key, checkpoint="bbbb")
    assert not store.has(*key)  # a row from a checkpoint is not a checkpoint-free planner's row
    assert not store.has("simple2d", "train", "fsdmp", 64, 1, checkpoint="aaaa")


def test_a_row_with_a_null_stream_is_an_eval_stream_row(tmp_path):
    """Rows read back from a per-query CSV (older rows there have no stream) are the eval stream's."""
    store = ResultStore(tmp_path / "s")
    key = ("warehouse", "train", "gpmp", 64, 0)
    store.write(dict(zip(("env", "setting", "method", "N", "query"), key, strict=True), checkpoint_id=None,
                     stream=None, valid=1.0))
    assert store.has(*key) and not store.has(*key, stream="val")


def test_rows_made_with_other_planner_settings_are_redone(tmp_path):
    """A changed sampler or guidance default (e.g. a per-environment guidance weight) redoes the
    rows: the row records the planner's settings id, and the FSD-MP id covers the guidance config."""
    store = ResultStore(tmp_path / "s")
    key = ("dense2d", "extra", "fsdmp", 64, 0)
    env = get_env("dense2d")
    planner = get_planner_class("fsdmp")
    now = planner(env).settings_id(True)
    store.write(dict(zip(("env", "setting", "method", "N", "query"), key, strict=True), checkpoint_id="aaaa",
                     settings_id=now, valid=1.0))
    assert store.has(*key, checkpoint="aaaa", settings=now)
    other = planner(env, guide_overrides={"weight": 7.0}).settings_id(True)
    assert other != now and not store.has(*key, checkpoint="aaaa", settings=other)
    assert planner(env).settings_id(False) != now  # the guidance config only matters when guided
    # a row from before settings ids were recorded is kept, and the store says which cell it is in
    legacy = ("dense2d", "extra", "fsdmp", 64, 1)
    store.write(dict(zip(("env", "setting", "method", "N", "query"), legacy, strict=True), checkpoint_id="aaaa",
                     valid=1.0))
    assert not store.unchecked_settings
    assert store.has(*legacy, checkpoint="aaaa", settings=other)
    assert store.unchecked_settings == {"dense2d/extra/fsdmp/N64"}


def test_baselines_settings_ids_cover_their_guidance_defaults(monkeypatch):
    """A changed guidance default of MPD or MPD-Spline (here the hinge margin) redoes their guided
    rows and leaves the prior-only rows alone."""
    env = get_env("dense2d")
    mpd = get_planner_class("mpd")
    guided, prior = mpd(env).settings_id(True), mpd(env).settings_id(False)
    monkeypatch.setattr(mpd, "guide_defaults", {**mpd.guide_defaults, "margin": 0.07})
    assert mpd(env).settings_id(True) != guided and mpd(env).settings_id(False) == prior
    spline = get_planner_class("mpd-spline")
    guided, prior = spline(env).settings_id(True), spline(env).settings_id(False)
    own = spline.guide_defaults
    monkeypatch.setattr(spline, "guide_defaults", lambda self: {**own(self), "margin": 0.07})
    assert spline(env).settings_id(True) != guided and spline(env).settings_id(False) == prior


def test_table_flags_cells_mixing_checkpoints_or_settings():
    from fsdbench.evaluation.tables import mixed_cells

    rows = _hand_rows().assign(checkpoint_id="a", settings_id="s")
    assert mixed_cells(rows) == []
    one = (rows["method"] == "fsdmp") & (rows["N"] == 64) & (rows["query"] == 3)
    rows.loc[one, "checkpoint_id"] = "b"
    assert mixed_cells(rows) == ["simple2d fsdmp train N=64: rows from 2 checkpoints"]
    rows.loc[one, ["checkpoint_id", "settings_id"]] = ["a", "t"]
    assert mixed_cells(rows) == ["simple2d fsdmp train N=64: rows from 2 planner settings"]
    rows.loc[one, "settings_id"] = None  # a row from before settings were recorded
    assert mixed_cells(rows) == ["simple2d fsdmp train N=64: 1 row from before planner settings were "
                                 "recorded, beside newer ones"]


def test_endpoint_clearance_split_partitions_queries_by_their_endpoints(workdir):
    env = get_env("simple2d")
    starts, goals = queries.load(env, "eval", 30)
    rows = pd.DataFrame({"env": "simple2d", "method": "fsdmp", "setting": "train", "N": 64,
                         "query": np.arange(30), "valid": np.linspace(0, 1, 30)})
    split = endpoint_clearance_split(rows, 0.05).iloc[0]
    far = ValidityChecker(env, "train", margin=0.05)
    is_far = far.configs_valid(starts) & far.configs_valid(goals)
    assert 0 < split["far queries"] == is_far.sum() and split["near queries"] == 30 - is_far.sum() > 0
    np.testing.assert_allclose(split["far valid"], 100 * rows["valid"][is_far].mean(), atol=0.05)
    np.testing.assert_allclose(split["near valid"], 100 * rows["valid"][~is_far].mean(), atol=0.05)
    # a zero cutoff puts every query (all collision-free at the dataset cutoff) on the far side
    assert endpoint_clearance_split(rows, 0.0).iloc[0]["far queries"] == 30


def test_table_reads_a_consolidated_csv_like_the_store(tmp_path):
    from typer.testing import CliRunner

    from fsdbench.cli import app

    store = ResultStore(tmp_path / "store")
    for rec in _hand_rows().to_dict("records"):
        store.write(rec)
    store.consolidate(tmp_path / "per_query.csv")
    runner = CliRunner()
    from_store = runner.invoke(app, ["table", "--which", "benchmark", "--store", str(store.root),
                                     "--query-set", "dataset"])
    from_csv = runner.invoke(app, ["table", "--which", "benchmark", "--store", str(tmp_path / "per_query.csv"),
                                     "--query-set", "dataset"])
    assert from_store.exit_code == from_csv.exit_code == 0
    # the table says which store it read (stderr), then prints the same table from either
    assert from_csv.output.splitlines()[0] == f"store: {tmp_path / 'per_query.csv'}"
    assert "| Simple2D | FSD-MP | 90.0 [" in from_csv.output
    assert from_csv.output.splitlines()[1:] == from_store.output.splitlines()[1:]
    missing = runner.invoke(app, ["table", "--store", str(tmp_path / "absent.csv")])
    # main() turns a UserError into exit code 2 (tests/test_cli.py); here it surfaces as the exception
    assert isinstance(missing.exception, UserError) and "no results store at" in str(missing.exception)


def test_learning_curve_figure_draws_each_logged_resolution():
    """FSD-MP logs N=64 and N=1024; MPD, tied to its grid, logs N=64 only: one line per logged N."""
    from fsdbench.evaluation.plots import learning_curve_figure

    two = [{"step": s, "train_seconds": 60.0 * s, "val_loss": 0.1 / s, "val_valid_N64": 0.1 * s,
            "val_valid_N1024": 0.1 * s} for s in (1, 2, 3)]
    one = [{"step": s, "train_seconds": 60.0 * s, "val_loss": 0.2 / s, "val_valid_N64": 0.05 * s} for s in (1, 2)]
    fig = learning_curve_figure({"fsdmp": two, "mpd": one})
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels == ["fsdmp N=64", "fsdmp N=1024", "mpd N=64"]
    np.testing.assert_allclose(fig.axes[0].get_lines()[2].get_ydata(), [5.0, 10.0])


def test_plot_curves_overlays_several_methods_against_training_time(tmp_path, monkeypatch):
    """`fsdbench plot curves --method a,b` puts both methods' logs in one figure; a missing log is named."""
    import json

    from typer.testing import CliRunner

    from fsdbench.cli import app

    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path))
    for method in ("fsdmp", "mpd-spline"):
        d = tmp_path / "models" / method / "simple2d"
        d.mkdir(parents=True)
        d.joinpath("log.jsonl").write_text("\n".join(json.dumps(
            {"step": s, "train_seconds": 60.0 * s, "val_loss": 0.1 / s, "val_valid_N64": 0.1 * s,
             "val_valid_N1024": 0.1 * s}) for s in (1, 2)) + "\n")
    runner = CliRunner()
    out = tmp_path / "fig"
    ok = runner.invoke(app, ["plot", "curves", "--env", "simple2d", "--method", "fsdmp,mpd-spline", "--out", str(out)])
    assert ok.exit_code == 0, ok.output
    assert (out / "learning_curve_fsdmp_vs_mpd-spline_simple2d.png").stat().st_size > 0
    missing = runner.invoke(app, ["plot", "curves", "--env", "simple2d", "--method", "fsdmp,mpd", "--out", str(out)])
    assert isinstance(missing.exception, UserError) and "no training log for mpd" in str(missing.exception)


def test_progress_off_a_terminal_prints_plain_lines_with_rate_and_eta():
    """Piped output: a long stage prints a line when a task finishes (and at most one per interval
    before), with done/total, its fields, the rate and the ETA; no escape codes."""
    from rich.console import Console

    from fsdbench.runtime import PlainProgress, progress_bar

    buf = io.StringIO()
    console = Console(file=buf, width=80)
    with progress_bar(console, True, "loss {task.fields[loss]}") as bar:
        assert isinstance(bar, PlainProgress)
        task = bar.add_task("train", total=3, loss="-")
        for step in (1, 2, 3):
            bar.update(task, completed=step, loss=f"{0.1 * step:.2f}")
    lines = buf.getvalue().splitlines()
    assert lines[-1].startswith("train: 3/3 loss 0.30 | ") and "/s" in lines[-1] and "ETA 0 s" in lines[-1]
    assert len(lines) == 1 and "\x1b" not in buf.getvalue()  # finished within the interval: one line


def test_validation_stream_rows_are_their_own_and_never_taken_for_the_tables_queries(workdir, tmp_path):
    """`eval --stream val` plans the validation queries (for tuning): its rows say so, its queries
    are not the eval stream's, and its store refuses eval-stream rows (and the reverse)."""
    store = ResultStore(tmp_path / "s")
    run(_spec(settings=["train"], Ns=[64], queries=3, stream="val"), store, progress=False)
    val = store.rows().sort_values("query")
    assert set(val.stream) == {"val"} and len(val) == 3
    val_starts = queries.select(get_env("simple2d"), "train", 3, kind="val")[1]
    eval_starts = queries.select(get_env("simple2d"), "train", 3)[1]
    assert not np.allclose(val_starts, eval_starts)
    assert len(select_queries(val, "reference")) == 3  # selected on the validation stream
    with pytest.raises(UserError, match="holds val-stream rows"):
        run(_spec(settings=["train"], Ns=[64], queries=3), store, progress=False)
    other = ResultStore(tmp_path / "e")
    run(_spec(settings=["train"], Ns=[64], queries=1), other, progress=False)
    with pytest.raises(UserError, match="holds eval-stream rows"):
        run(_spec(settings=["train"], Ns=[64], queries=1, stream="val"), other, progress=False)


def test_table_two_builds_each_environment_on_the_queries_all_its_cells_share():
    """A cell evaluated on more queries than its neighbours (here FSD-MP at N=64, 4 queries against
    2) is cut to the shared ones, so Table II's change across N is not a change of queries; the
    other environment keeps its own set."""
    rows = pd.DataFrame(
        [dict(env="dense2d", setting="train", method=m, N=N, query=q, valid=1.0 if q < 2 else 0.0, success=1.0,
              samples=10, plan_seconds=0.1)
         for m in ("fsdmp", "fsdmp-fno") for N in (32, 64) for q in range(4 if (m, N) == ("fsdmp", 64) else 2)]
        + [dict(env="warehouse", setting="train", method="fsdmp", N=32, query=q, valid=0.5, success=1.0,
                samples=10, plan_seconds=0.1) for q in range(3)])
    md = render(rows, "ablation", "md", vs_paper=False)
    fsd = next(line for line in md.splitlines() if line.startswith("| FSD-MP |")).split(" | ")
    assert [c.split(" [")[0] for c in fsd[1:3]] == ["100.0", "100.0"]  # not 50.0 on all four at N=64
    assert "| Dense2D | FSD-MP | 2 × 10 |" in md and "| Warehouse | FSD-MP | 3 × 10 |" in md
    csv = pd.read_csv(io.StringIO(render(rows, "ablation", "csv")))
    assert set(csv[csv.env == "dense2d"].queries) == {2}


def test_table_one_holds_only_its_own_columns_not_table_two_resolutions():
    """FSD-MP evaluated at N=32 for Table II (by another model) is no cell of Table I: its CSV has
    only the N=64 / 1024 cells and its model note names only the model behind them."""
    rows = pd.DataFrame([dict(env="dense2d", setting="train", method="fsdmp", N=N, query=q, valid=1.0,
                              success=1.0, samples=10, plan_seconds=0.1, checkpoint_id=ck, checkpoint_step=10)
                         for N, ck in ((32, "table-two-model"), (64, "table-one-model")) for q in range(2)])
    csv = pd.read_csv(io.StringIO(render(rows, "benchmark", "csv")))
    assert set(csv.N) == {64}
    md = render(rows, "benchmark", "md", vs_paper=False)
    assert "table-one-model" in md and "table-two-model" not in md
    assert "table-two-model" in render(rows, "ablation", "md", vs_paper=False)


def test_paired_difference_uses_the_shared_queries_only():
    from fsdbench.evaluation.tables import paired_difference

    rows = pd.DataFrame([dict(env="simple2d", setting="train", method=m, N=64, query=q, valid=v)
                         for m, q, v in (("a", 0, 0.5), ("a", 1, 0.6), ("a", 2, 0.1), ("b", 0, 0.7), ("b", 1, 0.8))])
    r = paired_difference(rows, "simple2d", "a", "b", "train", 64)
    assert r["queries"] == 2 and abs(r["difference"] - 20.0) < 1e-9 and abs(r["a"] - 55.0) < 1e-9
    assert r["lo"] <= r["difference"] <= r["hi"]
    with pytest.raises(UserError, match="share no query"):
        paired_difference(rows, "simple2d", "a", "b", "train", 1024)


def test_bench_keeps_the_sections_it_does_not_measure(tmp_path, monkeypatch):
    """`bench --only S` rewrites section S of perf.md and keeps the others' text."""
    from fsdbench.evaluation import bench

    text = "\n".join(["# Performance", "", "old header", "", "## Validity checker", "", "old checker", "",
                      "## Training step (batch 128)", "", "training rows", "", "## Planning time, x", "",
                      "planning rows", "", "## Dataset throughput", "", "dataset rows", ""])
    parts = bench._sections_of(text)
    assert set(parts) == set(bench.SECTIONS)
    assert parts["training"] == ["## Training step (batch 128)", "", "training rows", ""]
    (tmp_path / "perf.md").write_text(text)
    monkeypatch.setattr(bench, "dataset_section", lambda: ["## Dataset throughput", "", "new dataset rows", ""])
    monkeypatch.setattr(bench, "gemm_peak_gflops", lambda **kw: 1.0)  # the header's figure, not under test
    bench.run(tmp_path, [], only=("dataset",))
    out = (tmp_path / "perf.md").read_text()
    assert "training rows" in out and "planning rows" in out and "old checker" in out
    assert "new dataset rows" in out and "dataset rows\n" not in out.replace("new dataset rows", "")
    assert "Sections measured at this date: dataset" in out
