"""Text from files, logs and the command line, made safe to print. Light: the CLI imports it at start."""

from __future__ import annotations

import re

from rich.markup import escape

# What must never reach a terminal as it is: C0/C1 controls (escape sequences rewrite the screen, or
# what the user believes was printed), and the bidirectional overrides that reorder text.
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u200b-\u200f\u202a-\u202e\u2066-\u2069\ufeff]")


def plain(text) -> str:
    """Text safe for a terminal: controls shown as escapes (\\x1b), everything else as it is."""
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), str(text))


def shown(text) -> str:
    """plain(), for a place where Rich reads markup: text that looks like markup is printed as text."""
    return escape(plain(text))
