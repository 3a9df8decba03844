"""Exit codes of the CLI (docs/reliability.md): usage errors are 2 with click's message, never an internal error."""

from __future__ import annotations

import pytest

from groundmap.cli.main import main


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run"], "Missing argument 'recording'"),
        (["stereo"], "Missing argument"),
        (["run", "rec", "--bogus"], "No such option: --bogus"),
        (["no-such-command"], "No such command"),
    ],
)
def test_a_usage_error_exits_2_with_clicks_message(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "internal error" not in err
