"""``hilservo claims``: Section V's qualitative claims and the tolerances, on both tables rerun."""

from __future__ import annotations


def cmd_claims(args) -> int:
    from hilservo.paper.claims import check, format_claims
    from hilservo.paper.tables import run_table

    tables = {n: run_table(n, progress=not args.no_progress) for n in (1, 2)}
    results = check(tables)
    print(format_claims(results, only_failed=not args.all))
    return 0


def register(sub) -> None:
    p = sub.add_parser("claims", help="rerun both tables (direct) and check Section V's claims and tolerances")
    p.add_argument("--all", action="store_true", help="list the met claims too")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_claims)
