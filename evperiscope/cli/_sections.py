"""Shared plumbing of ``eval`` and ``bench``: one sub-command per section module.

A section's command-line module ``evperiscope.cli.<command>_<name>`` (e.g.
``cli/eval_pose.py``) exposes ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> Report``, calling the library's typed function
(``evperiscope.eval.pose``...); ``ON_REQUEST = True`` keeps a long section out
of the run of every section. A section without such a module is loaded from
the library package itself. Every section takes ``--json``.
"""

from __future__ import annotations

import argparse
import importlib


def _import_optional(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise


def load_sections(package: str, names: list[str], command: str | None = None) -> dict[str, object]:
    mods = {}
    for name in names:
        mod = _import_optional(f"{__package__}.{command}_{name}") if command else None
        mod = mod if mod is not None else _import_optional(f"{package}.{name}")
        if mod is not None:
            mods[name] = mod
    return mods


def register_sectioned(sub, command: str, package: str, names: list[str], help_: str, run_all: bool) -> None:
    from ..report import Report, emit

    p = sub.add_parser(command, help=help_, description=help_)
    p.add_argument("--json", action="store_true", help="print a machine-readable JSON result on stdout")
    secs = p.add_subparsers(dest="section", metavar="SECTION")
    mods = load_sections(package, names, command)
    for name, mod in mods.items():
        sp = secs.add_parser(name, help=mod.HELP, description=mod.HELP)
        sp.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                        help="print a machine-readable JSON result on stdout")
        mod.add_arguments(sp)
        sp.set_defaults(func=lambda a, m=mod: emit(m.run(a), a.json))

    def _all(args):
        if not run_all:
            p.print_help()
            return 2
        full = Report(f"evperiscope {command}: all sections")
        for name, mod in mods.items():
            if getattr(mod, "ON_REQUEST", False):  # a long run (bench soak): only when named
                full.notes.append(f"[{name}] not run: name it (evperiscope {command} {name})")
                continue
            sp = argparse.ArgumentParser()
            mod.add_arguments(sp)
            a = sp.parse_args([])
            a.json = args.json
            rep = mod.run(a)
            for t in rep.tables:
                t.title = f"[{name}] {t.title}".strip()
            full.tables += rep.tables
            full.notes += [f"[{name}] {n}" for n in rep.notes]
            full.data[name] = rep.data
        emit(full, args.json)
        return 0

    p.set_defaults(func=_all)
