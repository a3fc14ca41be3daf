"""One command-line vocabulary (services/cli/main.py): walks the real argparse tree of ``lsp`` and checks that
every command names run directories ``--run-dir`` (inputs ``--vae-run-dir`` / ``--prior-run-dir`` /
``--lowlevel-run-dir``), bus namespaces ``--namespace``, takes the one preset list, has ``--seed`` where it
trains or acts, describes every group and flag with its default, and shows an example."""
from __future__ import annotations

import argparse
import contextlib
import importlib
import io

import pytest

from services.cli.common import PRESETS, STAGE_PRESETS

cli_main = importlib.import_module("services.cli.main")   # ``services.cli.main`` is also the name of its function

# Commands whose own output or input is one run directory (a clip store, a PNG or an .npz file is not one).
RUN_DIR_COMMANDS = {"train vae", "encode", "train prior", "eval vae", "eval prior", "train lowlevel", "train highlevel",
                    "learner", "up", "compare", "plan", "serve prior", "eval highlevel", "bench prior", "demo"}
# Commands with a Zenoh session of their own, or that start a run's processes.
BUS_COMMANDS = {"actor", "actors", "learner", "up", "status", "serve prior", "prior sample", "highlevel actor", "router"}
# Commands that train a model or step an environment with a policy.
SEED_COMMANDS = {"train vae", "train prior", "train lowlevel", "train highlevel", "learner", "actor", "actors", "up", "demo",
                 "highlevel actor", "compare", "plan", "render", "serve prior", "bench env"}
# The old spellings that deploy files and scripts may still use: (command, old flag, new dest).
ALIASES = [("train vae", "--out", "run_dir"), ("encode", "--run", "run_dir"), ("train prior", "--run", "run_dir"),
           ("eval vae", "--run", "run_dir"), ("eval prior", "--run", "run_dir"), ("compare", "--run", "vae_run_dir"),
           ("compare", "--out", "run_dir"), ("plan", "--run", "vae_run_dir"), ("plan", "--lowlevel-run", "lowlevel_run_dir"),
           ("train highlevel", "--out", "run_dir"), ("serve prior", "--checkpoint", "run_dir"),
           ("serve prior", "--run", "namespace"), ("up", "--run", "namespace"), ("up", "--vae-run", "vae_run_dir"),
           ("up", "--prior-run", "prior_run_dir"), ("status", "--run", "namespace"), ("actor", "--run", "namespace"),
           ("highlevel actor", "--vae-run", "vae_run_dir"), ("learner", "--prior-checkpoint", "prior_run_dir"),
           ("router", "--run", "namespace"), ("eval highlevel", "--vae-run", "vae_run_dir"), ("demo", "--out", "run_dir")]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _tree():
    """(groups {name: parser}, commands {"group name" or "name": parser}) of the real ``lsp`` parser."""
    cli = cli_main.build()
    groups, commands = {}, {}
    for name, parser in _subparsers(cli.parser).items():
        children = _subparsers(parser)
        if children:
            groups[name] = parser
            commands.update({f"{name} {child}": sub for child, sub in children.items()})
        else:
            commands[name] = parser
    return cli, groups, commands


CLI, GROUPS, COMMANDS = _tree()


def _options(parser) -> dict[str, argparse.Action]:
    return {opt: a for a in parser._actions for opt in a.option_strings}


def test_the_tree_is_the_real_one():
    assert {"data", "train", "eval", "bench", "serve", "prior", "highlevel"} <= set(GROUPS)
    assert RUN_DIR_COMMANDS | BUS_COMMANDS | SEED_COMMANDS <= set(COMMANDS), "a listed command is gone or renamed"


@pytest.mark.parametrize("name", sorted(RUN_DIR_COMMANDS))
def test_run_directories_are_run_dir(name):
    opts = _options(COMMANDS[name])
    assert "--run-dir" in opts and opts["--run-dir"].dest == "run_dir", f"lsp {name} has no --run-dir"
    assert opts["--run-dir"].metavar == "DIR"


def test_input_run_directories_are_named_run_dir():
    for name, parser in COMMANDS.items():
        for opt, action in _options(parser).items():
            if action.dest.endswith("_run") or action.dest in ("out_dir", "checkpoint", "prior_checkpoint"):
                pytest.fail(f"lsp {name} {opt}: dest {action.dest!r}; run directories end in _run_dir")
            if action.dest.endswith("run_dir"):
                assert action.option_strings[0] == "--" + action.dest.replace("_", "-"), (name, action.option_strings)


@pytest.mark.parametrize("name", sorted(BUS_COMMANDS))
def test_bus_commands_take_namespace(name):
    opts = _options(COMMANDS[name])
    assert "--namespace" in opts and opts["--namespace"].dest == "namespace", f"lsp {name} has no --namespace"
    assert opts["--namespace"].option_strings[0] == "--namespace"


def test_no_command_uses_run_for_two_things():
    for name, parser in COMMANDS.items():
        run = _options(parser).get("--run")
        if run is not None:
            assert run.option_strings[0] != "--run", f"lsp {name}: --run is only an old alias now"


@pytest.mark.parametrize("name, old, dest", ALIASES)
def test_old_spellings_still_parse_to_the_new_dest(name, old, dest):
    opts = _options(COMMANDS[name])
    assert old in opts, f"lsp {name} lost its old spelling {old}"
    assert opts[old].dest == dest


def test_every_preset_flag_has_the_same_choices():
    seen = {name: tuple(_options(p)["--preset"].choices) for name, p in COMMANDS.items() if "--preset" in _options(p)}
    assert len(seen) >= 8, seen
    assert set(seen.values()) == {PRESETS}, seen


def test_stage_presets_agree_with_the_stages_own_tables():
    from lsp_core.highlevel import harness
    from lsp_core.training import presets as model_presets
    from lsp_core.highlevel.presets import PLAN_PRESETS, SAC_PRESETS
    from lsp_core.lowlevel.presets import VMPO_PRESETS

    assert set(STAGE_PRESETS["models"]) == set(model_presets.PRESETS)
    assert set(STAGE_PRESETS["lowlevel"]) == set(VMPO_PRESETS)
    assert set(STAGE_PRESETS["highlevel"]) == set(SAC_PRESETS)
    assert set(STAGE_PRESETS["plan"]) == set(PLAN_PRESETS)
    for name in PRESETS:
        if name in STAGE_PRESETS["highlevel"]:
            harness.preset(name)
        else:
            with pytest.raises(ValueError):
                harness.preset(name)
    assert all(set(names) <= set(PRESETS) for names in STAGE_PRESETS.values())


def test_a_preset_a_stage_lacks_is_refused_naming_the_stage():
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_:
        cli_main.main(["train", "vae", "--preset", "small", "--run-dir", "x"])
    assert exit_.value.code == 2
    assert "--preset 'small'" in err.getvalue() and "paper, tiny" in err.getvalue()
    args = CLI.parser.parse_args(["train", "lowlevel", "--preset", "small"])
    assert args.preset == "small"


@pytest.mark.parametrize("name", sorted(SEED_COMMANDS))
def test_commands_that_train_or_act_take_seed(name):
    assert "--seed" in _options(COMMANDS[name]), f"lsp {name} has no --seed"


def test_every_group_has_a_description():
    for name, parser in GROUPS.items():
        assert parser.description, f"lsp {name} has no description"
    for name, parser in COMMANDS.items():
        assert parser.description, f"lsp {name} has no description"
        for group in parser._action_groups[2:]:                       # after positionals and options
            assert group.description, f"lsp {name}: argument group {group.title!r} has no description"


def test_every_flag_has_help_with_its_default():
    formatter = cli_main.HelpFormatter("lsp")
    missing = []
    for name, parser in COMMANDS.items():
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
                continue
            label = f"lsp {name} {'/'.join(action.option_strings) or action.dest}"
            if not action.help:
                missing.append(f"{label}: no help")
                continue
            takes_value = action.option_strings and action.nargs != 0 and not action.required
            if takes_value and "default" not in formatter._get_help_string(action).lower():
                missing.append(f"{label}: help does not say the default")
    assert not missing, "\n".join(missing)


def test_the_formatter_shows_defaults_once():
    helptext = COMMANDS["bench env"].format_help()
    assert "environments per batch (default: 16)" in " ".join(helptext.split())
    assert "(default: 16) (default" not in helptext


def test_every_command_shows_an_example_that_parses():
    for name, parser in COMMANDS.items():
        epilog = parser.epilog or ""
        assert epilog.startswith("example:\n  lsp "), f"lsp {name} has no example"
        example = epilog.split("\n", 1)[1].split()
        assert " ".join(example[1:1 + len(name.split())]) == name, f"lsp {name}: the example runs another command"
        args = CLI.parser.parse_args(example[1:])                      # the example's flags exist
        assert args.func is parser.get_default("func")
        assert "example:\n  lsp " in parser.format_help()              # and the formatter keeps its newline


def test_version():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        cli_main.main(["--version"])
    assert exit_.value.code == 0
    text = out.getvalue().strip()
    assert text.startswith("lsp ") and len(text) > len("lsp ")


def test_docs_and_deploy_files_use_the_new_names():
    """README, docs/ and deploy/ show the vocabulary above, not the old spellings kept as aliases."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    old = re.compile(r"--(run|vae-run|prior-run|lowlevel-run|checkpoint|prior-checkpoint)(?![-\w])")
    files = [root / "README.md", *sorted((root / "docs").glob("*.md")), *sorted(p for p in (root / "deploy").rglob("*")
                                                                            if p.is_file())]
    hits = []
    for path in files:
        # paragraphs and list items; the one that names the old spellings as aliases is exempt
        for chunk in re.split(r"\n\s*\n|\n- ", path.read_text(errors="replace")):
            if "spellings" not in chunk:
                hits += [f"{path.relative_to(root)}: {line.strip()}" for line in chunk.splitlines() if old.search(line)]
    assert not hits, "\n".join(hits)


def _deploy_command_lines(root) -> list[tuple[str, str]]:
    """(file, command) of every supervisord ``command=`` (with its indented continuation lines) and systemd
    ``ExecStart=`` under deploy/."""
    out = []
    for path in sorted((root / "deploy").glob("supervisord*.conf")):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if line.startswith("command="):
                parts = [line[len("command="):]]
                for nxt in lines[i + 1:]:
                    if not nxt.startswith((" ", "\t")):
                        break
                    parts.append(nxt.strip())
                out.append((path.name, " ".join(parts)))
    for path in sorted((root / "deploy" / "systemd").glob("*.service")):
        out += [(path.name, line[len("ExecStart="):]) for line in path.read_text().splitlines()
                if line.startswith("ExecStart=")]
    return out


def _placeholder(name: str) -> str:
    for key, value in (("PRESET", "tiny"), ("METHOD", "explore"), ("ENVS", "2"), ("ENDPOINT", "tcp/127.0.0.1:7447")):
        if key in name:
            return value
    return "x"


def _lsp_argv(command: str) -> list[list[str]]:
    """The ``lsp`` argument vectors in one deploy command line (a ``$(...)`` inside counts as one more)."""
    import re
    import shlex

    command = command.replace("%(process_num)d", "0").replace("%i", "0")
    command = re.sub(r"%\(ENV_(\w+)\)s|\$\{(\w+)\}|\$(?!\()(\w+)", lambda m: _placeholder(next(g for g in m.groups() if g)),
                     command)
    nested = re.findall(r"\$\(([^()]*)\)", command)
    command = re.sub(r"\$\(([^()]*)\)", "{}", command)
    words = shlex.split(command)
    if words[:2] == ["/bin/sh", "-c"]:
        words = shlex.split(words[2])
    while words and words[0] in ("exec", "/usr/bin/env"):
        words = words[1:]
    if words[1:3] == ["-m", "services.cli"]:
        words = ["lsp", *words[3:]]
    assert words[0] == "lsp", command
    return [words[1:]] + [argv for inner in nested for argv in _lsp_argv(inner)]


def test_deploy_command_lines_parse_with_the_real_parser():
    from pathlib import Path

    lines = _deploy_command_lines(Path(__file__).resolve().parents[2])
    assert len(lines) >= 14, lines
    for name, command in lines:
        for argv in _lsp_argv(command):
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                try:
                    args = CLI.parser.parse_args(argv)
                except SystemExit:
                    pytest.fail(f"{name}: `lsp {' '.join(argv)}` does not parse: {err.getvalue().strip()}")
            assert getattr(args, "func", None) is not None, (name, argv)
