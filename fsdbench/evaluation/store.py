"""Results store: one row per (env, setting, method, N, query).

Each row is its own small JSON file, written atomically (write, rename), under
<store>/<env>/<setting>/<method>/N<N>/q<query>.json. Re-running skips rows that exist and came
from the same checkpoint (a retrained model's rows are redone, never mixed with stale ones); an
interrupted run loses only the query in flight; concurrent runs never write the same temporary
file, and a row written twice has the same content. Shards of one evaluation write disjoint rows,
so copying their stores together gives the store of one unsharded run. `rows()` reads everything
into a pandas DataFrame; `consolidate()` writes it as one CSV (atomically), and `merge_into()`
puts its cells into an existing one such as results/per_query.csv.

An evaluation marks each cell it starts with a `pending-<id>.json` file listing the queries it will
write, and removes it once they are all written; a cell whose marker lists a missing row is
incomplete (an evaluation still running, or stopped), and `merge_into()` refuses it, since merging
it would replace a whole cell of the CSV with part of one.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

from fsdbench.data.storage import atomic_write_bytes
from fsdbench.errors import UserError

ROW_NAME = "q{:04d}.json"  # a row's file in its cell's folder
DEFAULT_STREAM = "eval"  # the stream of a row that names none (older rows; a per-query CSV's empty cells)


def row_streams(rows):
    """Each row's query stream, DEFAULT_STREAM where the DataFrame has no stream or a null one."""
    import pandas as pd

    if "stream" not in rows:
        return pd.Series(DEFAULT_STREAM, index=rows.index)
    return rows["stream"].fillna(DEFAULT_STREAM)


def row_matches(row: dict, checkpoint: str | None, settings: str | None, stream: str = DEFAULT_STREAM,
                samples: int | None = None, seed: int | None = None, checker: str | None = None) -> bool:
    """Whether a stored row is the row this run would write: produced by `checkpoint` (None: a
    planner without one) with the planner settings `settings` on the query stream `stream` (a row
    without one is of the eval stream), and, where given, with `samples` samples, seed `seed` and
    the validity checker `checker`. A row without a settings id (written before they were
    recorded) matches any settings; a null one (an empty cell of a per-query CSV) matches none."""
    if row.get("checkpoint_id") != checkpoint or (row.get("stream") or DEFAULT_STREAM) != stream:
        return False
    if row.get("settings_id", settings) != settings:
        return False
    return all(want is None or row.get(key) is None or row[key] == want
               for key, want in (("samples", samples), ("seed", seed), ("checker", checker)))


class ResultStore:
    CELL = ("env", "setting", "method", "N")  # one (planner, resolution) entry of a table
    ROW_KEY = (*CELL, "query")

    def __init__(self, root: Path):
        self.root = Path(root)
        self.unchecked_settings: set[str] = set()  # cells (folders) kept without a settings check

    def claim_stream(self, stream: str) -> None:
        """Bind the store to one query stream (`eval` or `val`): rows of both in one store would share
        query indices, so a run of the other stream is refused. A store without the mark is eval's."""
        mark = self.root / "STREAM"
        have = mark.read_text().strip() if mark.is_file() else ("eval" if any(self.root.glob("*/*/*/N*")) else None)
        if have is not None and have != stream:
            raise UserError(f"results store {self.root} holds {have}-stream rows; give the {stream} stream its own "
                            f"--store")
        if not mark.is_file():
            atomic_write_bytes(mark, (stream + "\n").encode())

    def row_path(self, env: str, setting: str, method: str, N: int, query: int) -> Path:
        return self.root / env / setting / method / f"N{N}" / ROW_NAME.format(query)

    def has(self, env: str, setting: str, method: str, N: int, query: int, checkpoint: str | None = None,
            settings: str | None = None, stream: str = DEFAULT_STREAM, samples: int | None = None,
            seed: int | None = None, checker: str | None = None) -> bool:
        """Whether the row exists and `row_matches` the run. A row written before settings were
        recorded matches any settings; it is counted in `unchecked_settings` so that the caller can
        say so."""
        p = self.row_path(env, setting, method, N, query)
        if not p.exists():
            return False
        try:
            row = json.loads(p.read_text())
        except (json.JSONDecodeError, OSError):
            return False  # unreadable: evaluate again (the rewrite is atomic)
        if not row_matches(row, checkpoint, settings, stream, samples, seed, checker):
            return False
        if "settings_id" not in row:
            self.unchecked_settings.add(str(p.parent.relative_to(self.root)))
        return True

    def begin_cell(self, env: str, setting: str, method: str, N: int, queries: list[int]) -> Path:
        """Mark the cell as being evaluated for `queries`; returns the marker for `end_cell`."""
        marker = self.row_path(env, setting, method, N, 0).parent / f"pending-{uuid.uuid4().hex[:12]}.json"
        atomic_write_bytes(marker, (json.dumps({"queries": [int(q) for q in queries]}) + "\n").encode())
        return marker

    @staticmethod
    def _missing_rows(marker: Path) -> int | None:
        """How many of the queries a cell's marker lists have no row yet; None: an unreadable marker."""
        try:
            queries = json.loads(marker.read_text())["queries"]
        except (json.JSONDecodeError, OSError, KeyError):
            return None
        return sum(not (marker.parent / ROW_NAME.format(q)).exists() for q in queries)

    @classmethod
    def end_cell(cls, marker: Path) -> None:
        """The cell's queries are written: remove its marker and any marker an earlier, stopped
        evaluation left whose queries are all written now."""
        marker.unlink(missing_ok=True)
        for old in marker.parent.glob("pending-*.json"):
            if cls._missing_rows(old) == 0:
                old.unlink(missing_ok=True)

    def incomplete_cells(self) -> dict[str, int | None]:
        """Cells (folders relative to the store) with queries an evaluation marked and did not write,
        and how many such queries each lacks (None: an unreadable marker, so the cell cannot be shown
        complete)."""
        out: dict[str, int | None] = {}
        for marker in sorted(self.root.glob("*/*/*/N*/pending-*.json")):
            missing = self._missing_rows(marker)
            if missing != 0:
                cell = str(marker.parent.relative_to(self.root))
                known = out.get(cell, 0)
                out[cell] = None if missing is None or known is None else known + missing
        return out

    def write(self, row: dict) -> None:
        p = self.row_path(row["env"], row["setting"], row["method"], row["N"], row["query"])
        atomic_write_bytes(p, (json.dumps(row, default=float) + "\n").encode())

    def rows(self):
        import pandas as pd

        recs = []
        for p in sorted(self.root.glob("*/*/*/N*/q*.json")):
            try:
                recs.append(json.loads(p.read_text()))
            except (json.JSONDecodeError, OSError):
                continue  # a row being replaced right now; the atomic rename makes this transient
        return pd.DataFrame.from_records(recs)

    def consolidate(self, path: Path) -> int:
        df = self.rows()
        if len(df):
            df = df.sort_values(list(self.ROW_KEY))
        atomic_write_bytes(path, df.to_csv(index=False).encode())
        return len(df)

    def merge_into(self, path: Path) -> tuple[int, int]:
        """Merge this store into a consolidated CSV such as results/per_query.csv: each (env,
        setting, method, N) cell the store holds replaces that cell's rows in the CSV (a retrained
        model's cell is never a mix of old and new rows); other cells are kept. Returns (rows
        replaced, rows now in the CSV)."""
        import pandas as pd

        incomplete = self.incomplete_cells()
        if incomplete:
            cell, missing = next(iter(incomplete.items()))
            more = f" (and {len(incomplete) - 1} more cells)" if len(incomplete) > 1 else ""
            what = ("an unreadable pending marker" if missing is None
                    else f"{missing} queries an evaluation started are missing")
            raise UserError(f"cell {cell} of {self.root} is incomplete: {what}{more}; let it finish or rerun the "
                            f"same `fsdbench eval` (or delete its pending-*.json to merge it as it is)")
        new = self.rows()
        if not len(new):
            raise UserError(f"the results store {self.root} is empty; run `fsdbench eval` first")
        if (row_streams(new) != DEFAULT_STREAM).any():
            raise UserError(f"the results store {self.root} holds validation-stream rows; only eval-stream rows "
                            "go into a per-query CSV of the tables")
        old = pd.read_csv(path) if path.is_file() else new.iloc[:0]
        cells = pd.MultiIndex.from_frame(new[list(self.CELL)]).unique()
        stale = pd.MultiIndex.from_frame(old[list(self.CELL)]).isin(cells)
        merged = pd.concat([old[~stale], new], ignore_index=True)
        merged = merged[list(old.columns) + [c for c in merged.columns if c not in old.columns]]
        merged = merged.sort_values(list(self.ROW_KEY))
        atomic_write_bytes(path, merged.to_csv(index=False).encode())
        return int(stale.sum()), len(merged)


LAST_STORE = "last_store.json"  # in the work directory: which store the last eval / reproduce wrote


def _last_stores() -> dict:
    """The work directory's record of the stores the last eval / reproduce runs wrote."""
    from fsdbench.runtime import workdir

    path = workdir() / LAST_STORE
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError:
        raise UserError(f"{path} is corrupt; delete it (the stores it points to are untouched)") from None


def record_last_store(root: Path, profile: str | None = None) -> None:
    """Remember `root` as the store the last `eval` (or `reproduce --profile P`) wrote here."""
    from fsdbench.runtime import workdir

    known = _last_stores()
    known["last"] = str(Path(root).resolve())
    if profile:
        known[profile] = known["last"]
    (workdir()).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(workdir() / LAST_STORE, (json.dumps(known, indent=1) + "\n").encode())


def last_store(profile: str | None = None) -> Path | None:
    """The store the last `eval` or `reproduce` wrote in this work directory (that of `reproduce
    --profile P` when `profile` is given), else <workdir>/store when it exists, else the released
    results/per_query.csv; None for a profile nothing was reproduced with."""
    from fsdbench import shipped
    from fsdbench.runtime import workdir

    known = _last_stores()
    if profile is not None:
        return Path(known[profile]) if profile in known else None
    if "last" in known:
        return Path(known["last"])
    return workdir() / "store" if (workdir() / "store").is_dir() else shipped.released_rows()
