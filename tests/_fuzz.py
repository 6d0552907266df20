"""Fuzz tests that show they reached their branches.

A fuzz test that accepts or refuses its input proves nothing about a branch its examples never reach:
150 examples all refused test no accepted input. So each fuzz test counts what its own examples did
(a local :class:`~collections.Counter`, filled by a hypothesis-decorated function defined inside the
plain test) and, once they have run, asks for a least count of each branch::

    def test_x():
        seen = Counter()

        @settings(...)
        @given(...)
        def examples(...):
            seen["accepted" if ... else "refused"] += 1

        examples()
        assert_reached(seen, {"accepted": 40, "refused": 40})

Nothing is shared between tests, so they pass or fail alike in any order or alone.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping


def assert_reached(seen: Counter, least: Mapping[str, int]) -> None:
    """Fail unless every outcome of ``least`` was counted in ``seen`` at least that many times."""
    short = {k: f"{seen[k]} < {n}" for k, n in least.items() if seen[k] < n}
    assert not short, f"branches reached too rarely: {short}; all outcomes: {dict(seen)}"
