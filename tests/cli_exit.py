"""The trainers' one-line command-line errors, as the tests expect them."""

import pytest


def expect_one_line_exit(capsys, main, prog: str, argv) -> str:
    """Run ``main(argv)``, expect exit code 2 and exactly one stderr line ``<prog>: error: ...``; return it."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), lines
    return lines[0]
