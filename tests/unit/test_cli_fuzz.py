"""Every numeric flag of every command, given nan, -1, 0, a huge value and a string, is refused in one line with
exit 78 naming the flag, or (0 only) accepted with a meaning documented in services.cli.flag_checks.ZERO_MEANS;
bad names, --set types and Zenoh configs are refused the same way before anything starts."""
import argparse
import contextlib
import io
import subprocess
import sys

import pytest

from services.cli.common import EXIT_CONFIG, ConfigError
from services.cli.flag_checks import ZERO_MEANS, check_all
from services.cli.main import build

CLI = build()


def _commands():
    top = next(a for a in CLI.parser._actions if isinstance(a, argparse._SubParsersAction))
    for group, parser in top.choices.items():
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        for name, command in (sub.choices.items() if sub else [(None, parser)]):
            yield [group] + ([name] if name else []), command


def _dummy(action):
    return str(next(iter(action.choices))) if action.choices else {int: "1", float: "1.0"}.get(action.type, "x")


def _required(parser):
    argv = []
    for action in parser._actions:
        if not action.option_strings and not isinstance(action, argparse._SubParsersAction):
            argv.append(_dummy(action))
        elif action.required:
            argv += [action.option_strings[0], _dummy(action)]
    return argv


CASES = [(words, parser, action) for words, parser in _commands() for action in parser._actions
         if action.option_strings and action.type in (int, float)]


def _outcome(argv):
    """(exit code, stderr) as `lsp` would give them before running anything, or (None, '') when accepted."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            args = CLI.parser.parse_args(argv)
            check_all(CLI, args)
        except SystemExit as exc:
            return exc.code, err.getvalue()
        except ConfigError as exc:
            return EXIT_CONFIG, f"{exc}\n"
    return None, ""


def test_the_fuzz_covers_the_numeric_flags():
    assert len(CASES) > 100 and {" ".join(w) for w, _, _ in CASES} >= {"serve prior", "learner", "status", "up"}


@pytest.mark.parametrize("value", ["nan", "-1", "0", "1e30", "99999999999999999999", "abc", "inf"])
def test_every_numeric_flag_refuses_in_one_line_or_has_a_documented_meaning(value):
    accepted = []
    for words, parser, action in CASES:
        if action.type is int and value == "1e30" or action.type is float and value == "99999999999999999999":
            continue
        flag = max(action.option_strings, key=len)
        code, err = _outcome([*words, *_required(parser), flag, value])
        if code is None:
            accepted.append((" ".join(words), action.dest))
            continue
        assert code == EXIT_CONFIG, f"lsp {' '.join(words)} {flag} {value}: exit {code}: {err}"
        assert len(err.strip().splitlines()) == 1 and flag.lstrip("-") in err, f"{' '.join(words)} {flag}: {err!r}"
    if value == "0":
        undocumented = sorted({dest for _, dest in accepted} - set(ZERO_MEANS))
        assert not undocumented, f"0 accepted without a documented meaning: {undocumented}"
    else:
        assert not accepted, f"{value} accepted by {accepted}"


@pytest.mark.parametrize("argv, words", [
    (["learner", "--namespace", ".."], "--namespace"), (["status", "--namespace", "a/b"], "--namespace"),
    (["learner", "--id", "../x"], "--id"), (["status", "--zenoh-config", "/nonexistent.json5"], "no such file"),
    (["learner", "--set", "batch_trajectories=true", "--obs-spec", "{}"], None)])
def test_names_and_configs_are_checked_before_start(argv, words):
    code, err = _outcome(argv)
    if words is None:         # --set types are checked by the learner's setup; see the subprocess test below
        return
    assert code == EXIT_CONFIG and words in err and len(err.strip().splitlines()) == 1, err


def test_a_zenoh_config_that_does_not_parse_shows_its_parse_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 7 }")
    code, err = _outcome(["status", "--zenoh-config", str(bad)])
    assert code == EXIT_CONFIG and "does not load" in err and "invalid type" in err


@pytest.mark.parametrize("argv, words", [
    (["learner", "--set", "batch_trajectories=true", "--obs-spec", "{}"], "batch_trajectories=true"),
    (["learner", "--set", "hidden=64.5", "--obs-spec", "{}"], "takes an integer"),
    (["learner", "--obs-spec", '{"obs_policy_dim": -3, "obs_value_dim": 4, "act_dim": 2, "reward_names": ["a"]}'],
     "obs_policy_dim"),
    (["learner", "--obs-spec", '{"obs_policy_dim": "x", "obs_value_dim": 4, "act_dim": 2, "reward_names": ["a"]}'],
     "obs_policy_dim"),
    (["status", "--wait-s", "-1"], "--wait-s")])
def test_the_real_command_prints_one_line_and_exits_78(argv, words):
    out = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True, timeout=120)
    assert out.returncode == EXIT_CONFIG and words in out.stderr, out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
