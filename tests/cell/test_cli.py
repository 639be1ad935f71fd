"""The CLI surface: help with examples, no command, unknown flags."""

from cell.cli import main


def test_help_shows_examples(capsys):
    """`cell --help` lists commands and a copy-pasteable example."""
    code = main(["--help"])
    out = capsys.readouterr().out
    assert code == 0
    assert "check" in out and "cell check --sim" in out


def test_command_help_shows_example(capsys):
    """`cell check --help` shows an example line."""
    code = main(["check", "--help"])
    out = capsys.readouterr().out
    assert code == 0
    assert "example:" in out and "cell check --sim" in out


def test_unknown_flag_exits_2(capsys):
    """An unknown flag is a usage error with exit code 2."""
    assert main(["check", "--frobnicate"]) == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_no_config_source_is_a_config_error(capsys):
    """`cell check` without --sim or --config says how to pick one."""
    assert main(["check"]) == 2
    assert "--sim" in capsys.readouterr().out


def test_check_refuses_a_target_the_checkpoint_does_not_know(capsys):
    """`cell check --sim --set task.target=cupp` fails with one line naming 'cupp' and the valid classes."""
    code = main(["check", "--sim", "--no-connect", "--set", "task.target=cupp"])
    captured = capsys.readouterr()
    assert code != 0 and "Traceback" not in captured.err
    bad = [line for line in captured.out.splitlines() if " FAIL " in line]
    assert len(bad) == 1 and bad[0].startswith("target")
    assert "'cupp'" in bad[0] and "did you mean 'cup'?" in bad[0] and "valid targets:" in bad[0]
    assert "stapler" in bad[0] and "cup" in bad[0].split("valid targets:")[1]


def test_check_config_error_is_the_first_line(capsys):
    """A config file that does not exist is the preflight's one config line, with exit 2."""
    assert main(["check", "--config", "/nonexistent.yaml"]) == 2
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 and out[0].startswith("config") and " FAIL " in out[0] and "/nonexistent.yaml" in out[0]
