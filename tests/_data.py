"""Where the tests find the paper's full data: ``../shared/data`` beside the checkout (never an
absolute path); tests that need it skip, saying so, where it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

#: The shared data folder beside the checkout.
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def needs_shared(*parts: str):
    """A skip mark for tests that need ``SHARED_DATA / parts`` (a folder or a file)."""
    path = SHARED_DATA.joinpath(*parts)
    return pytest.mark.skipif(
        not path.exists(), reason=f"needs the shared data {path} (../shared beside the checkout)"
    )
