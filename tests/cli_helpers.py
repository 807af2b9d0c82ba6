"""Helpers shared by the CLI error-path tests (tests/test_cli_errors*.py)."""


def stderr_without_traceback(capsys) -> str:
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return cap.err


def one_error_line(err: str, cmd: str) -> str:
    """The single 'jsnake CMD: error: ...' paragraph of stderr."""
    lines = [ln for ln in err.splitlines() if ln.startswith(f"jsnake {cmd}: error: ")]
    assert len(lines) == 1, err
    return lines[0]
