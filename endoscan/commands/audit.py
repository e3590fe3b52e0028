"""`endoscan audit verify`: check the audit log's hash chain (server.audit_chain) in a data directory's database.

Exit 0 when the chain is whole, 1 naming the first row edited, deleted or inserted, 2 when there is no database to
check. It reads only, so it may run beside a running server. The head it prints (the last row's id and hash) is
worth noting elsewhere: the chain itself cannot show that the newest rows were deleted, a head noted earlier can.
"""

from __future__ import annotations

import argparse
import datetime

from endoscan.cli import CommandError
from endoscan.commands.serve import add_data_dir_argument


def register(subparsers: argparse._SubParsersAction) -> None:
    audit = subparsers.add_parser("audit", help="the console server's audit log")
    actions = audit.add_subparsers(dest="audit_action", metavar="ACTION", required=True)
    verify = actions.add_parser("verify", help="check the audit log's hash chain; exit 1 naming the first break")
    add_data_dir_argument(verify)
    audit.set_defaults(handler=_verify)


def _verify(args: argparse.Namespace) -> int:
    from server.settings import DataDir
    from server.store import StoreError, verify_audit

    path = DataDir(args.data_dir).database
    try:
        report, migration = verify_audit(path)
    except StoreError as error:
        raise CommandError(str(error)) from None
    if migration is not None:
        when = datetime.datetime.fromtimestamp(migration["time"], datetime.UTC).isoformat(timespec="seconds")
        print(
            f"note: rows up to {migration['through_id']} ({migration['rows']} rows) were written before the chain "
            f"existed and were chained at the migration on {when}: a change made to them before then cannot be seen"
        )
    if report.problem is not None:
        print(f"audit chain BROKEN in {path}: {report.problem} ({report.rows} rows before it are intact)")
        return 1
    head = "no rows" if report.head_id is None else f"head row {report.head_id} {report.head_hash}"
    print(f"audit chain intact in {path}: {report.rows} rows, {head}")
    return 0
