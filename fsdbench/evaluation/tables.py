"""Table I (benchmark) and Table II (ablation) from the results store, in md / csv / latex."""

from __future__ import annotations

import math
from functools import cache
from importlib import resources

import numpy as np
import pandas as pd

from fsdbench.errors import UserError
from fsdbench.evaluation.metrics import bootstrap_interval, wilson_interval
from fsdbench.evaluation.store import row_streams
from fsdbench.registry import get_env, split_method

ENVS = ("simple2d", "dense2d", "spheres3d", "warehouse")
ENV_TITLES = {"simple2d": "Simple2D", "dense2d": "Dense2D", "spheres3d": "Spheres3D", "warehouse": "Warehouse"}
#: the paper's Table I methods, in its order; the other registered planners form a second block
BENCH_METHODS = ("gpmp", "mpd", "mpd-retrain", "mpd-spline", "fsdmp")
METHOD_TITLES = {"gpmp": "GPMP", "mpd": "MPD", "mpd-retrain": "MPD-Retrain", "mpd-spline": "MPD-Spline",
                 "fsdmp": "FSD-MP", "fsdmp-cl": "FSD-MP-CL", "mpd-cl": "MPD-CL", "mpd-spline-cl": "MPD-Spline-CL",
                 "fsdmp-fno": "FNO", "fsdmp-white": "White Noise", "fsdmp-unet": "UNet"}
#: the fair comparison's learned planners at one N=64 model each, paper objective and `-cl` variant
#: (`plot compute`), and the planners that train nothing, drawn as lines beside them
COMPUTE_METHODS = ("fsdmp", "fsdmp-cl", "mpd", "mpd-cl", "mpd-spline", "mpd-spline-cl")
COMPUTE_REFERENCES = ("gpmp", "ompl-rrtconnect")
BENCH_COLS = [("train", 64), ("train", 1024), ("extra", 64), ("extra", 1024)]
ABL_METHODS = ("fsdmp", "fsdmp-fno", "fsdmp-white", "fsdmp-unet")
ABL_ENVS = ("dense2d", "warehouse")
ABL_N = (32, 64, 256, 512, 1024)
# cells the paper marks "--": a method that does not apply at that N
NOT_APPLICABLE = {("mpd", 1024), ("mpd-cl", 1024), ("mpd-retrain", 64)}
#: Table I's blocks: the paper's methods, the other registered planners, probe models
BLOCK_TITLES = {"paper": "the paper's methods", "extension": "beyond the paper",
                "classical": "classical reference (outside the paper's comparison; s/sample: planning time per sample)",
                "probe": "probe models (not part of the benchmark)"}


def method_title(method: str) -> str:
    """The display name of a method: `FSD-MP`, or a probe's label (`fsdmp@width128`) as it is."""
    return METHOD_TITLES.get(method, method)


@cache
def method_block(method: str) -> str:
    """Where a stored method belongs: "paper" (the paper's Table I methods), the planner's own
    `table_block` otherwise ("extension", "ablation" for Table II's variants, "reference" for a
    sanity planner that `eval --methods all` leaves out), or "probe" (a probe model, `name@tag`, or
    a name no installed planner has)."""
    from fsdbench.registry import get_planner_class, planner_names

    if method in BENCH_METHODS:
        return "paper"
    if split_method(method)[1] or method not in planner_names():
        return "probe"
    return get_planner_class(method).table_block


def bench_methods(agg: pd.DataFrame, env: str | None = None, include_probes: bool = False) -> dict[str, list[str]]:
    """Table I's methods per block: the paper's five always, then the other registered planners with
    rows (in `env`; extensions and sanity references alike), then the probe models with rows when
    `include_probes`."""
    present = sorted(set(agg.method if env is None else agg[agg.env == env].method)) if len(agg) else []
    blocks = {"paper": list(BENCH_METHODS),
              "extension": [m for m in present if method_block(m) in ("extension", "reference")],
              "classical": [m for m in present if method_block(m) == "classical"]}
    if include_probes:
        blocks["probe"] = [m for m in present if method_block(m) == "probe"]
    return blocks


def probe_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """The rows of probe models (`method_block` "probe"), which the default tables leave out."""
    if rows is None or not len(rows):
        return rows
    return rows[[method_block(m) == "probe" for m in rows.method]]


def aggregate(rows: pd.DataFrame) -> pd.DataFrame:
    """One line per (env, method, setting, N): success and valid (%) with 95% intervals."""
    out = []
    if rows is None or not len(rows):
        return pd.DataFrame(columns=["env", "method", "setting", "N", "success", "valid", "queries", "samples"])
    for key, g in rows.groupby(["env", "method", "setting", "N"]):
        n = len(g)
        succ = g["success"].to_numpy(dtype=float)
        val = g["valid"].to_numpy(dtype=float)
        lo_s, hi_s = wilson_interval(float(succ.sum()), n)
        lo_v, hi_v = bootstrap_interval(val)
        out.append(dict(zip(["env", "method", "setting", "N"], key, strict=True),
                        success=100 * succ.mean(), valid=100 * val.mean(),
                        success_lo=100 * lo_s, success_hi=100 * hi_s, valid_lo=100 * lo_v, valid_hi=100 * hi_v,
                        queries=n, samples=int(g["samples"].sum()),
                        plan_seconds=float(g["plan_seconds"].mean()) if "plan_seconds" in g else math.nan,
                        **_model_of(g)))
    return pd.DataFrame(out)


def _model_of(cell: pd.DataFrame) -> dict:
    """The model behind a cell's rows: checkpoint id(s) and training steps ("" / NaN: no model)."""
    ids = sorted(cell["checkpoint_id"].dropna().astype(str).unique()) if "checkpoint_id" in cell else []
    steps = cell["checkpoint_step"].dropna() if "checkpoint_step" in cell else pd.Series(dtype=float)
    return {"model": "+".join(ids), "train_steps": float(steps.max()) if len(steps) else math.nan}


def mixed_cells(rows: pd.DataFrame) -> list[str]:
    """Cells whose rows come from more than one checkpoint or planner settings id (a partial
    re-evaluation after retraining, or after a changed default)."""
    out = []
    if rows is None or not len(rows):
        return out
    cells = ["env", "method", "setting", "N"]
    if "checkpoint_id" in rows:
        n = rows.assign(checkpoint_id=rows["checkpoint_id"].fillna("none")).groupby(cells)["checkpoint_id"].nunique()
        out += [f"{e} {m} {s} N={N}: rows from {k} checkpoints" for (e, m, s, N), k in n.items() if k > 1]
    if "settings_id" in rows:
        for (e, m, s, N), ids in rows.groupby(cells)["settings_id"]:
            if ids.nunique() > 1:
                out.append(f"{e} {m} {s} N={N}: rows from {ids.nunique()} planner settings")
            elif ids.isna().any() and ids.notna().any():  # the store kept them unchecked (ResultStore.has)
                k = int(ids.isna().sum())
                out.append(f"{e} {m} {s} N={N}: {k} row{'s' * (k != 1)} from before planner settings "
                           "were recorded, beside newer ones")
    return out


def paper_tables() -> tuple[pd.DataFrame, pd.DataFrame]:
    data = resources.files("fsdbench.evaluation").joinpath("data")
    t1 = pd.read_csv(data.joinpath("paper-table1.csv").open())
    t2 = pd.read_csv(data.joinpath("paper-table2.csv").open())
    return t1, t2


def _fmt(v) -> str:
    return "--" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"


def _cell(agg, env, method, setting, N, field, paper=None):
    """`ours [95 % interval]`, with `(paper, difference)` when `paper` is given; `--` where the
    paper's table marks the cell not applicable, `n/r` where it has no rows."""
    if (method, N) in NOT_APPLICABLE:
        return "--"
    m = agg[(agg.env == env) & (agg.method == method) & (agg.setting == setting) & (agg.N == N)]
    if not len(m):
        ours = "n/r"
    else:
        r = m.iloc[0]
        ours = f"{r[field]:.1f} [{r[field + '_lo']:.1f}, {r[field + '_hi']:.1f}]"
    pv = paper_figure(paper, env, method, setting, N, field)
    if paper is None:
        return ours
    if not len(m) or math.isnan(pv):
        return f"{ours} ({_fmt(pv)})"
    return f"{ours} ({_fmt(pv)}, {m.iloc[0][field] - pv:+.1f})"


def paper_figure(paper: pd.DataFrame | None, env: str, method: str, setting: str, N: int, field: str) -> float:
    """The paper's figure for a cell (NaN where it has none or `paper` is None)."""
    if paper is None or field not in paper:
        return math.nan
    p = paper[(paper.env == env) & (paper.method == method) & (paper.N == N)]
    if "setting" in paper:
        p = p[p.setting == setting]
    v = p.iloc[0][field] if len(p) else math.nan
    return math.nan if v is None else float(v)


def benchmark_table(agg: pd.DataFrame, vs_paper: bool = True, include_probes: bool = False
                    ) -> dict[str, pd.DataFrame]:
    """Table I, one frame per block (`bench_methods`); blocks without rows are left out."""
    paper = paper_tables()[0] if vs_paper else None
    recs: dict[str, list] = {}
    for env in ENVS:
        for block, methods in bench_methods(agg, env, include_probes).items():
            for method in methods:
                rec = {"Env": ENV_TITLES[env], "Method": method_title(method)}
                for setting, N in BENCH_COLS:
                    group = "Train" if setting == "train" else "Extra"
                    for field, title in (("success", "Succ."), ("valid", "Valid")):
                        rec[f"{group} N={N} {title}"] = _cell(agg, env, method, setting, N, field,
                                                              paper if block == "paper" else None)
                    if block == "classical":
                        rec[f"{group} N={N} s/sample"] = _seconds_per_sample(agg, env, method, setting, N)
                recs.setdefault(block, []).append(rec)
    return {block: pd.DataFrame(r) for block, r in recs.items()}


def _seconds_per_sample(agg, env, method, setting, N) -> str:
    m = agg[(agg.env == env) & (agg.method == method) & (agg.setting == setting) & (agg.N == N)]
    if not len(m) or math.isnan(m.iloc[0].plan_seconds):
        return "n/r"
    r = m.iloc[0]
    return f"{r.plan_seconds * r.queries / r.samples:.3g}"


def ablation_table(agg: pd.DataFrame, vs_paper: bool = True) -> pd.DataFrame:
    paper = paper_tables()[1] if vs_paper else None
    recs = []
    for method in ABL_METHODS:
        rec = {"Method": METHOD_TITLES[method]}
        for env in ABL_ENVS:
            for N in ABL_N:
                rec[f"{ENV_TITLES[env]} N={N}"] = _cell(agg, env, method, "train", N, "valid", paper)
        recs.append(rec)
    return pd.DataFrame(recs)


def _paper_fmt(v: float) -> str:
    return "--" if math.isnan(v) else f"{v:g}"  # as the paper prints it


def compare_table(agg: pd.DataFrame) -> pd.DataFrame:
    """Every Table I cell we ran, one line each, next to the paper's: queries, success, valid with
    its 95 % interval, and the difference in valid rate (results/RESULTS.md)."""
    paper = paper_tables()[0]
    recs = []
    order = {e: i for i, e in enumerate(ENVS)}
    cells = agg[agg.method.map(method_block) == "paper"].assign(_env=lambda d: d.env.map(order))
    for r in cells.sort_values(["_env", "method", "setting", "N"]).itertuples():
        p_succ, p_valid = (paper_figure(paper, r.env, r.method, r.setting, r.N, f) for f in ("success", "valid"))
        recs.append({"env": ENV_TITLES[r.env], "method": method_title(r.method),
                     "setting": "extra (guided)" if r.setting == "extra" else "train (prior)", "N": int(r.N),
                     "queries × samples": f"{r.queries} × {round(r.samples / r.queries)}",
                     "success (ours / paper)": f"{r.success:.0f} / {_paper_fmt(p_succ)}",
                     "valid, ours [95 % CI] / paper": f"{r.valid:.1f} [{r.valid_lo:.1f}, {r.valid_hi:.1f}] / "
                                                      f"{_paper_fmt(p_valid)}",
                     "Δ valid": "--" if math.isnan(p_valid) else f"{r.valid - p_valid:+.1f}"})
    return pd.DataFrame(recs)


def long_csv(agg: pd.DataFrame, which: str, include_probes: bool = False) -> pd.DataFrame:
    """The machine-readable form, one line per cell: env, method, block, setting, N, success and
    valid with their 95 % intervals, the paper's figures, queries, samples and the model
    (checkpoint id, training steps)."""
    if not len(agg):
        return agg
    blocks = agg.method.map(method_block)
    if which == "ablation":
        keep = in_table_two(agg)
    else:
        keep = in_table_one(agg) & blocks.isin(["paper", "extension", "reference", "classical",
                                                *(["probe"] if include_probes else [])])
    paper = paper_tables()[0 if which == "benchmark" else 1]
    out = agg[keep].assign(block=blocks[keep])
    for field in ("success", "valid"):
        out[f"paper_{field}"] = [paper_figure(paper, r.env, r.method, r.setting, r.N, field)
                                 if r.block == "paper" or which == "ablation" else math.nan for r in out.itertuples()]
    cols = ["env", "method", "block", "setting", "N", "success", "valid", "success_lo", "success_hi", "valid_lo",
            "valid_hi", "paper_success", "paper_valid", "queries", "samples", "model", "train_steps", "plan_seconds"]
    return out[cols].sort_values(["env", "method", "setting", "N"]).round(3)


def to_markdown(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(r[c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def to_latex(df: pd.DataFrame, caption: str) -> str:
    cols = list(df.columns)
    body = [" & ".join(str(r[c]).replace("%", r"\%") for c in cols) + r" \\" for _, r in df.iterrows()]
    return "\n".join([
        r"\begin{table}[htb]", r"\centering", rf"\caption{{{caption}}}",
        r"\begin{tabular}{" + "l" * 2 + "c" * (len(cols) - 2) + "}", r"\toprule",
        " & ".join(cols) + r" \\", r"\midrule", *body, r"\bottomrule", r"\end{tabular}", r"\end{table}", ""])


def first_queries(rows: pd.DataFrame, queries: int | None) -> pd.DataFrame:
    """Only the first `queries` queries of every cell (None: all), so that cells evaluated on
    different numbers of queries are compared on the same ones."""
    return rows if queries is None or not len(rows) else rows[rows["query"] < queries]


def in_table_one(df: pd.DataFrame) -> pd.Series:
    """Which rows (or cells) lie in one of Table I's (setting, N) columns; Table II's other
    resolutions of the same planners do not."""
    return pd.Series(pd.MultiIndex.from_arrays([df.setting, df.N]).isin(BENCH_COLS), index=df.index)


def in_table_two(df: pd.DataFrame) -> pd.Series:
    """Which rows (or cells) belong to Table II: its environments and variants, training setting."""
    return df.env.isin(ABL_ENVS) & df.method.isin(ABL_METHODS) & (df.setting == "train")


def ablation_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """Table II's rows, in each environment only the queries that every one of its (method, N)
    cells has: a row's change across N and the gap between two rows are then measured on the same
    queries, however many each cell was evaluated on."""
    part = rows[in_table_two(rows)]
    keep = []
    for _, g in part.groupby("env"):
        shared = set.intersection(*(set(c["query"]) for _, c in g.groupby(["method", "N"])))
        keep.append(g[g["query"].isin(shared)])
    return pd.concat(keep) if keep else part


QUERY_SET_NOTES = {
    "reference": "Queries: the reference set, those of the fixed stream whose start and goal lie 0.05 beyond "
                 "the collision radius in the cell's setting (the reference's inference cutoff).",
    "dataset": "Queries: every query of the fixed stream (start and goal at the dataset cutoff, 0.02 on the "
               "point mass, so half of them start or end closer to an obstacle than the reference ever asks).",
}


def select_queries(rows: pd.DataFrame, query_set: str = "reference", queries: int | None = None) -> pd.DataFrame:
    """The rows of the query set's queries (`evaluation.queries`), only the first `queries` of the set
    in each (env, setting) if given: every cell of a setting is then built on the same queries."""
    from fsdbench.evaluation import queries as query_sets

    query_sets.check_query_set(query_set)
    if query_set == "dataset" or not len(rows):
        return first_queries(rows, queries)
    keep = []
    streams = row_streams(rows)
    for (env_name, setting, stream), g in rows.groupby(["env", "setting", streams]):
        index = query_sets.set_indices(get_env(env_name), setting, int(g["query"].max()) + 1, query_set, kind=stream)
        keep.append(g[g["query"].isin(index[:queries] if queries is not None else index)])
    return pd.concat(keep).sort_index()


def render(rows: pd.DataFrame, which: str = "all", fmt: str = "md", vs_paper: bool = True,
           queries: int | None = None, note: str = "", include_probes: bool = False) -> str:
    """The tables as text, from the first `queries` queries of every cell (see `first_queries`);
    `note` is a line under the Markdown titles (e.g. which query set)."""
    rows = first_queries(rows, queries)
    if which == "compare":
        return to_markdown(compare_table(aggregate(rows)))
    parts = []
    for w in (["benchmark", "ablation"] if which == "all" else [which]):
        agg = aggregate(rows if w == "benchmark" else ablation_rows(rows))
        if fmt == "csv":
            parts.append(long_csv(agg, w, include_probes).to_csv(index=False))
            continue
        blocks = (benchmark_table(agg, vs_paper, include_probes) if w == "benchmark"
                  else {"paper": ablation_table(agg, vs_paper)})
        title = ("Table I: success / valid rate (%) per environment, method, setting and N"
                 if w == "benchmark" else "Table II: valid rate (%) across N, prior only")
        if fmt == "latex":
            parts += [to_latex(df, f"{title}: {BLOCK_TITLES[b]}" if w == "benchmark" else title)
                      for b, df in blocks.items()]
            continue
        cells = "ours [95 % interval] (paper, difference)" if vs_paper else "ours [95 % interval]"
        shared = (" An environment's cells are all built on the queries every one of them has."
                  if w == "ablation" else "")
        header = (f"Cells: {cells}; '--': not applicable; 'n/r': not run yet.{shared}"
                  + (f"\n\n{note}" if note else ""))
        body = [to_markdown(df) if w == "ablation" else f"#### {BLOCK_TITLES[b].capitalize()}\n\n" + to_markdown(df)
                for b, df in blocks.items()]
        parts.append(f"### {title}\n\n{header}\n\n" + "\n".join(body) + models_note(agg, w, include_probes))
    return "\n".join(parts)


def models_note(agg: pd.DataFrame, which: str, include_probes: bool = False) -> str:
    """Under a Markdown table: per (env, method), the queries × samples of its cells, the training
    steps and compute (TFLOP, from the shipped model's manifest; "--": not recorded) and the
    checkpoint id of its model, marked "not shipped" where results/models lacks it (such cells
    cannot be regenerated from a clone)."""
    from fsdbench.shipped import shipped_ids

    cells = long_csv(agg, which, include_probes)
    if not len(cells):
        return ""
    shipped = shipped_ids()
    flops = {ck: m["budget"]["flops"] for ck, m in shipped.items() if (m.get("budget") or {}).get("flops")}
    lines = ["| Env | Method | queries × samples per cell | training steps | training TFLOP | model |",
             "|---|---|---|---|---|---|"]
    order = {e: i for i, e in enumerate(ENVS)}
    for (_, env, method), g in cells.assign(_e=cells.env.map(order)).groupby(["_e", "env", "method"]):
        per = sorted({f"{int(r.queries)} × {round(r.samples / r.queries)}" for r in g.itertuples()})
        ids = sorted({m for ms in g.model if ms for m in ms.split("+")})
        steps_of = {}  # each model's training steps, listed in the order of its id
        for ms, n in zip(g.model, g.train_steps, strict=True):
            for m in (ms.split("+") if ms and not math.isnan(n) else []):
                steps_of[m] = max(steps_of.get(m, 0), int(n))
        steps = ", ".join(f"{steps_of[m]:,}" if m in steps_of else "--" for m in ids) or "--"
        tflop = ", ".join(f"{flops[m] / 1e12:.2f}" if m in flops else "--" for m in ids) or "--"
        lines.append(f"| {ENV_TITLES.get(env, env)} | {method_title(method)} | {', '.join(per)} | {steps} | "
                     f"{tflop} | {', '.join([m if m in shipped else f'{m} (not shipped)' for m in ids] or ['none (no training)'])} |")
    return ("\nEach cell's queries, samples, training budget (TFLOP: the shipped model's manifest) and model "
            "(checkpoint id; 'not shipped': results/models lacks it, so the cell cannot be regenerated from a "
            "clone):\n\n" + "\n".join(lines) + "\n")


def endpoint_clearance_split(rows: pd.DataFrame, clearance: float) -> pd.DataFrame:
    """Valid rate per cell, split by whether a query's start and goal both lie more than `clearance`
    beyond the robot's collision radius in the cell's setting: it shows how much of a cell's loss
    sits on queries that begin or end close to an obstacle (a dataset built with a wider cutoff
    never starts there)."""
    from fsdbench.evaluation import queries as query_sets
    out = []
    for (env_name, setting), g in rows.groupby(["env", "setting"]):
        env = get_env(env_name)
        starts, goals = query_sets.load(env, "eval", int(g["query"].max()) + 1)
        far = query_sets.endpoints_clear(env, setting, starts, goals, clearance)
        for (method, N), cell in g.groupby(["method", "N"]):
            is_far = far[cell["query"].to_numpy(dtype=int)]
            rec = {"env": env_name, "method": method, "setting": setting, "N": int(N)}
            for part, mask in (("far", is_far), ("near", ~is_far)):
                rec[f"{part} queries"] = int(mask.sum())
                rec[f"{part} valid"] = round(100 * float(cell["valid"][mask].mean()), 1) if mask.any() else math.nan
            out.append(rec)
    return pd.DataFrame(out)


def paired_difference(rows: pd.DataFrame, env: str, a: str, b: str, setting: str, N: int) -> dict:
    """Valid rate of method `b` minus method `a` (points) on the queries both have in one cell, with a
    95 % bootstrap interval of the mean per-query difference: the comparison of two models (or two
    settings) on the same queries, tighter than two separate intervals."""
    cell = rows[(rows.env == env) & (rows.setting == setting) & (rows.N == N)]
    va = cell[cell.method == a].set_index("query").valid
    vb = cell[cell.method == b].set_index("query").valid
    if va.index.duplicated().any() or vb.index.duplicated().any():
        raise UserError(f"{env} {setting} N={N}: a query has several rows of one method (rows of two query "
                        "streams in one file?); compare rows of one store")
    shared = va.index.intersection(vb.index)
    if not len(shared):
        raise UserError(f"{a} and {b} share no query in {env} {setting} N={N}")
    diff = (vb[shared] - va[shared]).to_numpy(dtype=float)
    lo, hi = bootstrap_interval(diff)
    return {"queries": len(shared), "a": 100 * float(va[shared].mean()), "b": 100 * float(vb[shared].mean()),
            "difference": 100 * float(diff.mean()), "lo": 100 * lo, "hi": 100 * hi}


def valid_rate_curve(rows: pd.DataFrame, env: str, method: str, setting: str = "train") -> dict[int, float]:
    agg = aggregate(rows)
    m = agg[(agg.env == env) & (agg.method == method) & (agg.setting == setting)]
    return {int(r.N): float(r.valid) for r in m.itertuples()}


__all__ = ["aggregate", "render", "benchmark_table", "ablation_table", "long_csv", "np"]
