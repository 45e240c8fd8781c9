"""`hil scenarios`: list the built-in cases, or print one as a file to start your own from.

`hil scenarios case2 > my-case.toml` writes the built-in case 2, comments included; edit
it and run `hil run my-case.toml` (the comments of the built-in files say what each key
means; a misspelt or out-of-range key is refused by name).
"""

from __future__ import annotations

import argparse

from hil.commands.common import UsageError, add_output_args, emit, example
from hil.scenario import builtin_names, load_scenario


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("scenarios", help="list the built-in scenarios, or print one",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=example("hil scenarios", "hil scenarios --json",
                                             "hil scenarios case2 > my-case.toml"))
    p.add_argument("name", nargs="?", metavar="NAME",
                   help="print this built-in scenario's TOML (as shipped, with its comments)")
    add_output_args(p)
    p.set_defaults(func=run)


def result_json(rows: list[dict]) -> dict:
    """`--json` of hil scenarios: one entry per built-in case."""
    return {"command": "scenarios", "scenarios": rows}


def run(args: argparse.Namespace) -> int:
    names = builtin_names()
    if args.name is not None:
        if args.name not in names:
            raise UsageError(f"{args.name!r} is no built-in scenario (hil scenarios lists "
                             f"them: {', '.join(names)})")
        s = load_scenario(args.name)
        emit(args, lambda: s.text.rstrip("\n"),
             lambda: {"command": "scenarios", "name": s.name, "toml": s.text})
        return 0
    rows = []
    for name in names:
        s = load_scenario(name)
        rows.append({"name": name, "carriages": s.n, "end_s": s.end, "dt_s": s.dt,
                     "description": s.description})
    width = max(len(name) for name in names)
    emit(args, lambda: "\n".join(f"{r['name']:<{width}} n={r['carriages']}  {r['end_s']:g} s  "
                                 f"{r['description']}" for r in rows),
         lambda: result_json(rows))
    return 0
