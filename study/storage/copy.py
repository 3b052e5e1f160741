"""A database copied between any two stores (SQLite ↔ PostgreSQL, or the same kind), with
its ids, and verified: per table, the row count and a SHA-256 of the rows' contents.

The content hash reads each table ordered by its key (:data:`.migrations.TABLES`) and hashes
every row as JSON, numbers as Python gives them back (an integer, or a float by its exact
``repr``; the samples, all numbers, as float64 bytes); a NaN counts as NULL and -0.0 as
0.0, because that is how SQLite stores them. Equal hashes mean equal rows, value for value,
whatever the backend.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math

from study.storage.base import Store
from study.storage.errors import StoreError
from study.storage.migrations import TABLES

__all__ = ["TableDigest", "CopyResult", "table_digests", "content_digest", "copy_database"]

#: Rows per batch read from the source and written to the destination.
_BATCH = 5000


@dataclasses.dataclass(frozen=True)
class TableDigest:
    """One table's rows: how many, and the SHA-256 of their contents in key order."""
    table: str
    rows: int
    sha256: str


@dataclasses.dataclass(frozen=True)
class CopyResult:
    """What :func:`copy_database` copied and what it found on both sides after."""
    study_ids: tuple
    source: tuple          # TableDigest per table, of the rows copied, in the source
    copied: tuple          # the same, read back from the destination

    @property
    def verified(self) -> bool:
        return self.source == self.copied

    def text(self) -> str:
        lines = []
        for a, b in zip(self.source, self.copied):
            ok = "ok" if a == b else "DIFFERS"
            lines.append(f"{a.table:15s} {a.rows:9d} rows  {a.sha256[:16]}  "
                         f"{b.rows:9d} rows  {b.sha256[:16]}  {ok}")
        return "\n".join(lines)


def _value(v):
    if isinstance(v, float):
        if math.isnan(v):
            return None
        if v == 0.0:
            return 0.0      # -0.0 too: SQLite keeps an integral REAL as an integer, unsigned
    return v


def _where(table: str, study_ids) -> tuple[str, tuple]:
    """The rows of ``table`` that belong to the studies ``study_ids`` (None: every row)."""
    if study_ids is None:
        return "", ()
    marks = ", ".join("?" * len(study_ids))
    subjects = f"SELECT id FROM subjects WHERE study_id IN ({marks})"
    runs = f"SELECT id FROM runs WHERE subject_id IN ({subjects})"
    sql = {
        "studies": f"id IN ({marks})",
        "subjects": f"study_id IN ({marks})",
        "runs": f"subject_id IN ({subjects})",
        "questionnaires": f"subject_id IN ({subjects})",
        "samples": f"run_id IN ({runs})",
        "events": f"(study_id IN ({marks}) OR subject_id IN ({subjects}) "
                  f"OR run_id IN ({runs}))",
    }[table]
    n = sql.count("?") // len(study_ids)
    return " WHERE " + sql, tuple(study_ids) * n


def _select(table: str, study_ids) -> tuple[str, tuple]:
    cols, key = TABLES[table]
    where, args = _where(table, study_ids)
    names = ", ".join(f'"{c}"' for c in cols)
    return (f"SELECT {names} FROM {table}{where} ORDER BY "
            + ", ".join(f'"{k}"' for k in key)), args


def table_digests(store: Store, study_ids=None) -> tuple:
    """A :class:`TableDigest` per table (in :data:`TABLES` order), of every row or of those
    belonging to ``study_ids``, read in one snapshot."""
    with store.snapshot() as c:
        return _digests(c, study_ids)


def _digests(c, study_ids) -> tuple:
    out = []
    for table in TABLES:
        sql, args = _select(table, study_ids)
        h, n = hashlib.sha256(), 0
        cur = c.execute(sql, args)
        while True:
            batch = cur.fetchmany(_BATCH)
            if not batch:
                break
            if table == "samples":
                h.update(_samples_bytes(batch))
            else:
                for r in batch:
                    h.update(json.dumps([_value(v) for v in r]).encode())
                    h.update(b"\n")
            n += len(batch)
        out.append(TableDigest(table, n, h.hexdigest()))
    return tuple(out)


def _samples_bytes(batch) -> bytes:
    """The samples' rows (all numbers) as float64 bytes: NULL and NaN one NaN, -0.0 as 0.0
    (ids and ticks are exact below 2**53). 20 × faster than a row's JSON."""
    import numpy as np
    a = np.array([tuple(r) for r in batch], dtype=float)
    a[np.isnan(a)] = np.nan
    a[a == 0.0] = 0.0
    return a.tobytes()


def content_digest(store: Store, study_ids=None) -> str:
    """One SHA-256 over :func:`table_digests`: the database's contents at this moment,
    the same for a study and its copy in another backend."""
    h = hashlib.sha256()
    for d in table_digests(store, study_ids):
        h.update(f"{d.table} {d.rows} {d.sha256}\n".encode())
    return h.hexdigest()


def copy_database(src: Store, dst: Store, *, study_ids=None) -> CopyResult:
    """Copy every study (or those in ``study_ids``) from ``src`` into ``dst`` with their ids,
    in one transaction of ``dst``, then verify it.

    ``dst`` must hold none of the rows' ids (a copy never merges into or overwrites a
    study); :class:`StoreError` says which table clashes. Reads are one snapshot of ``src``,
    so a live server may keep writing meanwhile: the copy is of that moment.
    """
    if study_ids is not None:
        study_ids = tuple(int(s) for s in study_ids)
        with src.read() as c:
            have = {r[0] for r in c.execute("SELECT id FROM studies")}
        missing = [s for s in study_ids if s not in have]
        if missing:
            raise StoreError(f"no study {missing[0]} in {src.where}")
    if src.kind == dst.kind and src.db == dst.db:
        raise StoreError(f"{src.where} is both the source and the destination")
    if study_ids is None:
        with dst.read() as c:
            held = [t for t in TABLES if c.execute(f"SELECT 1 FROM {t} LIMIT 1").fetchone()]
        if held:
            raise StoreError(f"the destination {dst.where} is not empty (it has {held[0]}): "
                             "a whole database is copied into an empty one; give the studies "
                             "to copy into one that has others")
    with src.snapshot() as s, dst.tx() as d:
        source = _digests(s, study_ids)       # the moment that is copied
        copied_ids = study_ids if study_ids is not None else tuple(
            r[0] for r in s.execute("SELECT id FROM studies ORDER BY id"))
        for table, (cols, key) in TABLES.items():
            sql, args = _select(table, study_ids)
            names = ", ".join(f'"{c}"' for c in cols)
            insert = (f"INSERT INTO {table} ({names}) VALUES "
                      f"({', '.join('?' * len(cols))})")
            if key == ("id",):
                ids_sql, ids_args = _where(table, study_ids)
                clash = _first_clash(s, d, table, ids_sql, ids_args)
                if clash is not None:
                    raise StoreError(f"the destination {dst.where} already has {table} id "
                                     f"{clash}: copy into an empty database (or one without "
                                     f"these studies)")
            cur = s.execute(sql, args)
            while True:
                batch = cur.fetchmany(_BATCH)
                if not batch:
                    break
                if table == "samples" and dst.kind == "postgresql":
                    _copy_samples_pg(d, batch)
                elif table == "samples":      # both stores keep them normalised already
                    d.executemany(insert, batch)
                else:
                    d.executemany(insert, [tuple(_value(v) for v in r) for r in batch])
        if dst.kind == "postgresql":
            # Explicit ids leave the identities behind: the next row must not reuse one.
            for table, (cols, key) in TABLES.items():
                if key == ("id",):
                    d.execute(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                              f"COALESCE((SELECT MAX(id) FROM {table}), 1), "
                              f"(SELECT MAX(id) FROM {table}) IS NOT NULL)")
    return CopyResult(study_ids=copied_ids, source=source,
                      copied=table_digests(dst, study_ids))


def _copy_samples_pg(d, batch) -> None:
    """Samples into PostgreSQL by COPY (the writer's path), NULLs kept."""
    from study.storage.postgres import pg_insert_samples
    pg_insert_samples(d, [(rid, [tuple(r)[1:] for r in rows])
                          for rid, rows in itertools.groupby(batch, key=lambda r: r[0])])


def _first_clash(s, d, table: str, where: str, args) -> int | None:
    """The smallest id of ``table`` in the rows to copy that the destination already has."""
    ids = [r[0] for r in s.execute(f"SELECT id FROM {table}{where} ORDER BY id", args)]
    for i in range(0, len(ids), _BATCH):
        chunk = ids[i:i + _BATCH]
        row = d.execute(f"SELECT MIN(id) FROM {table} WHERE id IN "
                        f"({', '.join('?' * len(chunk))})", chunk).fetchone()
        if row is not None and row[0] is not None:
            return row[0]
    return None
