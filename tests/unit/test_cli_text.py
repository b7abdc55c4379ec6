"""What the CLI prints for people, for values a summary may leave undefined."""

from __future__ import annotations

from corral.cli import _err_text


def test_undefined_containment_error_is_said() -> None:
    assert _err_text({"containment_error_final": None}).startswith("undefined")
    assert _err_text({"containment_error_final": 0.01234}) == "0.0123"
