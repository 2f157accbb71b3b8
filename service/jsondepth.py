"""Nesting depth of JSON text, counted as it streams in (before any parser recurses into it).

Python's json module recurses once per level: a document nested a few thousand levels deep
raises RecursionError (a 500, or a failed job) instead of a clean refusal. ``DepthGauge`` counts
``[``/``{`` outside strings over chunks of any size and raises ``TooDeep`` past the limit.
"""

from __future__ import annotations

import re

MAX_DEPTH = 64
_TOKENS = re.compile(rb'[\[\]{}"\\]')


class TooDeep(ValueError):
    pass


class DepthGauge:
    def __init__(self, max_depth: int = MAX_DEPTH):
        self.max_depth = max_depth
        self.depth = 0
        self.in_string = False
        self.skip_first = False  # a backslash ended the last chunk: the next byte is escaped

    def feed(self, data: bytes) -> None:
        skip_at = 0 if self.skip_first else -1
        self.skip_first = False
        for m in _TOKENS.finditer(data):
            i = m.start()
            if i == skip_at:
                continue
            c = data[i]
            if self.in_string:
                if c == 0x5C:  # backslash: the next byte is escaped
                    if i + 1 == len(data):
                        self.skip_first = True
                    else:
                        skip_at = i + 1
                elif c == 0x22:
                    self.in_string = False
            elif c == 0x22:
                self.in_string = True
            elif c in (0x5B, 0x7B):
                self.depth += 1
                if self.depth > self.max_depth:
                    raise TooDeep(f"JSON nested deeper than {self.max_depth} levels")
            elif c in (0x5D, 0x7D):
                self.depth = max(0, self.depth - 1)


def check_depth(text: str | bytes, max_depth: int = MAX_DEPTH) -> None:
    g = DepthGauge(max_depth)
    g.feed(text.encode() if isinstance(text, str) else text)
