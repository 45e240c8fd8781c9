"""A sweep's output directory: the append-only point log, the manifest and the tables.

Every finished point is appended to `points.jsonl` (one strict-JSON line, flushed) as
soon as it arrives, so a killed sweep loses at most the points in flight; a resumed one
skips the ids already in the log. `results.csv` (and `results.parquet` when pyarrow is
installed) are rebuilt from the log in point order, so the table does not depend on the
order in which points finished, nor on where they ran.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import IO, Any

from hil.sweep.points import Point, point_settings
from hil.sweep.spec import Sweep, SweepError

LOG = "points.jsonl"
MANIFEST = "sweep.json"
TABLE = "results.csv"
PARQUET = "results.parquet"


def dumps(record: dict) -> str:
    """One record as strict JSON (a NaN here is a bug upstream: refuse it)."""
    return json.dumps(record, allow_nan=False, separators=(",", ":"), ensure_ascii=False)


class PointLog:
    """The append-only log of finished points in a sweep directory."""

    def __init__(self, out: Path, sweep: Sweep, *, restart: bool = False) -> None:
        self.out, self.path = out, out / LOG
        out.mkdir(parents=True, exist_ok=True)
        paired = {a.key: list(a.keys[1:]) for a in sweep.axes if a.paired}
        manifest = {"name": sweep.name, "source": sweep.source,
                    "fingerprint": sweep.fingerprint(),
                    "axes": [a.key for a in sweep.axes], "metrics": list(sweep.metrics),
                    **({"paired": paired} if paired else {})}
        old = out / MANIFEST
        if restart:
            self.path.unlink(missing_ok=True)
        elif old.exists() and self.path.exists():
            try:
                previous = json.loads(old.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                previous = {}
            if previous.get("fingerprint") != manifest["fingerprint"]:
                raise SweepError(sweep.source, "(out)",
                                 f"{out} holds the results of another sweep "
                                 f"({previous.get('name', '?')}, or this one before an edit): "
                                 "use another --out, or --restart to discard them")
        old.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        self.records = self._read()
        self._fh: IO[str] | None = None

    def _read(self) -> dict[str, dict]:
        """Records by id; a torn last line (killed mid-write) is dropped and cut off."""
        records: dict[str, dict] = {}
        if not self.path.exists():
            return records
        good = 0
        with open(self.path, "rb") as fh:
            for raw in fh:
                try:
                    record = json.loads(raw)
                except ValueError:
                    break
                if not raw.endswith(b"\n"):
                    break
                records[record["id"]] = record
                good += len(raw)
        if good != self.path.stat().st_size:
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
        return records

    def append(self, record: dict) -> None:
        if self._fh is None:
            self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (kept open)
        self._fh.write(dumps(record) + "\n")
        self._fh.flush()
        self.records[record["id"]] = record

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._fh = None


def rows(sweep: Sweep, points: list[Point], records: dict[str, dict]) -> list[dict[str, Any]]:
    """One row per finished point, in point order: axes, metrics, status, reason."""
    out = []
    for p in points:
        record = records.get(p.id)
        if record is None:
            continue
        row: dict[str, Any] = {"point": p.index}
        if sweep.monte_carlo:
            row["sample"] = p.sample
        row.update(dict(point_settings(sweep, p)))
        row.update({m: record["metrics"].get(m) for m in sweep.metrics})
        row["status"] = record["status"]
        row["reason"] = record["reason"]
        if "runaway_s" in record:  # for the figures; the reason has it in the CSV
            row["runaway_s"] = record["runaway_s"]
        out.append(row)
    return out


def columns(sweep: Sweep) -> list[str]:
    return (["point"] + (["sample"] if sweep.monte_carlo else [])
            + [k for a in sweep.axes for k in a.keys] + list(sweep.metrics)
            + ["status", "reason"])


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back to the same float
    return str(value)


def table_text(sweep: Sweep, table: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    cols = columns(sweep)
    writer.writerow(cols)
    for row in table:
        writer.writerow([_cell(row.get(c)) for c in cols])
    return buf.getvalue()


def write_tables(out: Path, sweep: Sweep, table: list[dict[str, Any]]) -> list[str]:
    """results.csv, and results.parquet if pyarrow is there; returns the names written."""
    (out / TABLE).write_text(table_text(sweep, table), encoding="utf-8")
    written = [TABLE]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        (out / PARQUET).unlink(missing_ok=True)
        return written
    data = {}
    for c in columns(sweep):
        values = [row.get(c) for row in table]
        if c in ("status", "reason") or any(isinstance(v, str) for v in values):
            data[c] = pa.array([None if v is None else str(v) for v in values], pa.string())
        elif all(v is None or (isinstance(v, int) and not isinstance(v, bool)) for v in values):
            data[c] = pa.array(values, pa.int64())
        else:
            data[c] = pa.array([None if v is None else float(v) for v in values], pa.float64())
    pq.write_table(pa.table(data), out / PARQUET)
    written.append(PARQUET)
    return written
