"""Terminal output as plain text, for tests that look for a message in it.

rich wraps text and draws panels at the terminal's width, which depends on the machine (COLUMNS,
the length of a temporary path). Collapsing whitespace and dropping the box-drawing characters
makes an assertion about a message hold at any width.
"""

import re

_BOX = re.compile("[\u2500-\u257f]")


def plain(output: str) -> str:
    return " ".join(_BOX.sub(" ", output).split())
