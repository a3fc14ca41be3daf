"""The ``lsp`` command line: ``lsp <group> <command> [flags]``.

Each module in ``services/cli/commands/`` owns some commands and exposes
``register(cli: CommandLine) -> None``. Modules are discovered at start-up, so adding a
command never means editing a central list. A module may also expose
``DEMO_STEPS = [(order, title, function(args, out_dir) -> dict)]`` that ``lsp demo`` runs in
ascending ``order``. Heavy imports (torch, mujoco) belong inside the handlers so that
``lsp --help`` stays fast.

Vocabulary shared by every command (``tests/unit/test_cli_vocabulary.py`` walks this tree and checks it):
``--run-dir DIR`` is the command's own run directory and ``--vae-run-dir`` / ``--prior-run-dir`` /
``--lowlevel-run-dir`` name input runs; ``--namespace NAME`` is a run's Zenoh namespace; ``--preset`` takes
``services.cli.common.PRESETS``; ``--seed`` on every command that trains or acts; every flag's help gives its
default, and every command's help ends with an example.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import Callable

import services.cli.commands as commands_pkg


GROUP_HELP = {
    "data": "clip stores: import, summarise and draw motion-capture clips (paper App. A)",
    "train": "train one stage into its run directory: vae, prior, lowlevel, highlevel",
    "eval": "evaluate trained runs on fixed held-out data or seeds: vae, prior, highlevel",
    "bench": "benchmarks; each prints JSON with ratios to a baseline measured in the same run",
    "serve": "long-running services on the Zenoh bus: prior",
    "prior": "query a running prior service (lsp serve prior)",
    "highlevel": "processes of distributed high-level SAC (paper App. C.4): actor, spec",
}


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the example's line breaks and appends ``(default: X)`` to a flag's help unless the help already
    says what the default is; a flag whose default is ``None`` must say it in its own words."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text.lower() or action.required or action.nargs == 0 or action.default is argparse.SUPPRESS:
            return text
        if action.default is None:
            return text
        if action.default == []:
            return text + " (default: none)"
        return text + " (default: %(default)s)"


def _example(example: str) -> str | None:
    return "example:\n  " + example if example else None


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("lsp")
    except PackageNotFoundError:
        return "unknown (not installed)"


class Parser(argparse.ArgumentParser):
    """argparse, with its errors as one line (``lsp <command>: <message>``) instead of the usage dump: a bad value
    (a string for a number, an unknown choice) exits 78 like every other refused flag, other usage errors 2."""

    def error(self, message: str):
        from services.cli.common import EXIT_CONFIG

        bad_value = message.startswith("argument ") and ("invalid" in message or "expected one argument" in message)
        self.exit(EXIT_CONFIG if bad_value else 2, f"{self.prog}: {message}\n")


class CommandLine:
    """Builds the argparse tree; ``command('train', 'vae', ...)`` adds ``lsp train vae``."""

    def __init__(self) -> None:
        self.parser = Parser(
            prog="lsp", description="Latent space priors for a simulated humanoid (Gehring et al., TMLR 2023).",
            formatter_class=HelpFormatter, epilog=_example("lsp demo --data ../shared/data/mocap"))
        self.parser.add_argument("--version", action="version", version=f"lsp {_version()}")
        self._top = self.parser.add_subparsers(dest="group", metavar="<group>")
        self._groups: dict[str, argparse._SubParsersAction] = {}
        self._group_parsers: dict[str, argparse.ArgumentParser] = {}
        self.demo_steps: list[tuple[int, str, Callable]] = []

    def group(self, name: str, help: str = "") -> argparse._SubParsersAction:
        help = help or GROUP_HELP.get(name, "")
        if name not in self._groups:
            gp = self._top.add_parser(name, help=help, description=help, formatter_class=HelpFormatter)
            gp.set_defaults(func=lambda args, gp=gp: (gp.print_help(), 2)[1])
            self._group_parsers[name] = gp
            self._groups[name] = gp.add_subparsers(dest="command", metavar="<command>")
        return self._groups[name]

    def command(self, group: str, name: str, func: Callable, help: str = "", group_help: str = "", example: str = ""):
        """Add ``lsp <group> <name>``; ``func(args) -> int`` runs it; ``example`` is one command line shown at
        the end of its help. Returns its parser."""
        parser = self.group(group, group_help).add_parser(name, help=help, description=help, epilog=_example(example),
                                                          formatter_class=HelpFormatter)
        parser.set_defaults(func=func)
        return parser

    def top(self, name: str, func: Callable, help: str = "", example: str = ""):
        """Add a top-level command ``lsp <name>`` (``example`` as in :meth:`command`)."""
        parser = self._top.add_parser(name, help=help, description=help, epilog=_example(example),
                                      formatter_class=HelpFormatter)
        parser.set_defaults(func=func)
        return parser


def build() -> CommandLine:
    cli = CommandLine()
    for info in sorted(pkgutil.iter_modules(commands_pkg.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands_pkg.__name__}.{info.name}")
        if hasattr(module, "register"):
            module.register(cli)
        cli.demo_steps.extend(getattr(module, "DEMO_STEPS", []))
    cli.demo_steps.sort(key=lambda step: step[0])
    return cli


ONE_LINE_ERRORS = (("services.bus.session", "BusUnavailable"),      # no router within --timeout
                   ("lsp_core.mocap.store", "StoreError"))          # a missing, empty or damaged clip store


def _one_line_errors() -> tuple[type, ...]:
    """The error types printed as one line (exit 1) instead of a traceback, from the modules already loaded
    (a command that never imported the store cannot raise StoreError; importing it here would cost seconds)."""
    return tuple(getattr(sys.modules[mod], cls) for mod, cls in ONE_LINE_ERRORS if mod in sys.modules)


def main(argv: list[str] | None = None) -> int:
    cli = build()
    args = cli.parser.parse_args(argv)
    if not getattr(args, "func", None):
        cli.parser.print_help()
        return 2
    args._cli = cli
    from services.cli.common import EXIT_CONFIG, ConfigError

    name = " ".join(a for a in (getattr(args, "group", None), getattr(args, "command", None)) if a)
    from services.cli.flag_checks import check_all

    try:
        check_all(cli, args)                     # every flag before anything starts
        result = args.func(args)
    except ConfigError as exc:
        print(f"lsp {name}: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG
    except Exception as exc:
        if not isinstance(exc, _one_line_errors()):
            raise
        print(f"lsp {name}: {exc}", file=sys.stderr, flush=True)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
