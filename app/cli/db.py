"""``lisc db``: a database between stores. ``copy`` copies every study (or some) from one
store to another, SQLite or PostgreSQL, and verifies the copy; ``digest`` prints each
table's row count and content hash (the same for a study and its copy in any backend)."""
from __future__ import annotations

import json

from .common import CLIError, existing_store

__all__ = ["register"]

_DB_HELP = "an SQLite file or postgresql://user@host:port/db"


def cmd_copy(args) -> int:
    from study import storage as st
    from study.storage.copy import copy_database
    src = existing_store(args.source, "--from")
    try:
        if st.is_url(args.dest):
            problem = None
        else:
            from pathlib import Path
            parent = Path(args.dest).parent
            problem = (f"{parent} is a file, not a folder" if parent.exists()
                       and not parent.is_dir() else None)
        if problem is not None:
            raise CLIError(f"--to: {problem}")
        try:
            dst = st.open_store(args.dest)
        except st.StoreError as exc:
            raise CLIError(f"--to: {exc}") from None
        try:
            result = copy_database(src, dst, study_ids=args.study_id or None)
        except st.StoreError as exc:
            raise CLIError(str(exc)) from None
        finally:
            dst.close()
    finally:
        src.close()
    if args.json:
        print(json.dumps({"studies": list(result.study_ids), "verified": result.verified,
                          "tables": [{"table": a.table, "rows": a.rows, "sha256": a.sha256,
                                      "copied_rows": b.rows, "copied_sha256": b.sha256}
                                     for a, b in zip(result.source, result.copied)]}))
    else:
        print(f"copied studies {', '.join(map(str, result.study_ids)) or '(none)'} from "
              f"{st.describe(args.source)} to {st.describe(args.dest)}")
        print(result.text())
        print("verified: every table has the same rows" if result.verified else
              "NOT VERIFIED: the copy differs from the source")
    if not result.verified:
        raise CLIError("the copy differs from the source (see the tables above)")
    return 0


def cmd_digest(args) -> int:
    from study.storage.copy import content_digest, table_digests
    store = existing_store(args.db)
    try:
        tables = table_digests(store, args.study_id or None)
        total = content_digest(store, args.study_id or None)
    finally:
        store.close()
    if args.json:
        print(json.dumps({"sha256": total, "tables": [
            {"table": d.table, "rows": d.rows, "sha256": d.sha256} for d in tables]}))
    else:
        for d in tables:
            print(f"{d.table:15s} {d.rows:9d} rows  {d.sha256}")
        print(f"{'contents':15s} {'':9s}       {total}")
    return 0


def register(sub) -> None:
    db = sub.add_parser("db", help="copy a database between stores; its content hash")
    dsub = db.add_subparsers(dest="db_command", required=True, parser_class=type(db))
    cp = dsub.add_parser("copy", help="copy studies between two stores and verify the copy")
    cp.add_argument("--from", dest="source", required=True, metavar="DB", help=_DB_HELP)
    cp.add_argument("--to", dest="dest", required=True, metavar="DB",
                    help=_DB_HELP + " (an SQLite file is created; a whole copy goes into "
                                    "an empty database)")
    cp.add_argument("--study-id", type=int, action="append", default=None,
                    help="copy this study (repeatable; default: every study)")
    cp.add_argument("--json", action="store_true")
    cp.set_defaults(fn=cmd_copy)
    dg = dsub.add_parser("digest", help="each table's row count and SHA-256 of its contents")
    dg.add_argument("--db", required=True, help=_DB_HELP)
    dg.add_argument("--study-id", type=int, action="append", default=None,
                    help="only this study's rows (repeatable)")
    dg.add_argument("--json", action="store_true")
    dg.set_defaults(fn=cmd_digest)
