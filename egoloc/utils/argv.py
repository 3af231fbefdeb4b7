"""Command lines in jsonargparse's spelling, for the commands that are typed ``main`` functions
(``egoloc locate``, ``egoloc ablate``): their users may spell options with dashes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence


def underscored(argv: Sequence[str], flags: Mapping[str, str] | None = None) -> list[str]:
    """``argv`` with its options in jsonargparse's spelling: ``--query-box=1,2`` ->
    ``--query_box=1,2``; a bare flag of ``flags`` is replaced by its value (``{"--no-report":
    "--report=false"}``); values are left as they are."""
    flags = dict(flags or {})
    out = []
    for arg in argv:
        name, eq, value = arg.partition("=")
        if not name.startswith("--") or name == "--":
            out.append(arg)
        elif not eq and (name in flags or name.replace("_", "-") in flags):
            out.append(flags.get(name) or flags[name.replace("_", "-")])
        else:
            out.append("--" + name[2:].replace("-", "_") + eq + value)
    return out
