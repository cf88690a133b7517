"""One rule for every command that reads a log: an input that stops before its end is an error.

A damaged or truncated MCAP (its reader stops at the damage, ``STOPPED_EARLY`` in its problems)
makes ``twin replay`` and ``twin convert`` exit 1 with one error line, after their output is
written and closed with everything read before the damage.
"""

from __future__ import annotations

import sys


def report_stopped_early(command: str, problems: list[str], kept: str) -> int:
    """1 after printing ``twin <command>: error: <damage>; <kept> (...)`` to stderr when one of
    ``problems`` says the input stopped early; else 0."""
    from twin.adapters.mcap.source import STOPPED_EARLY

    damage = next((p for p in problems if STOPPED_EARLY in p), None)
    if damage is None:
        return 0
    print(
        f"twin {command}: error: {damage}; {kept} "
        "(`twin recover` rebuilds the readable part of the log)",
        file=sys.stderr,
    )
    return 1
