"""Every numeric flag checked before anything starts (docs/CONTRACTS.md "Failing fast and clean errors").

:func:`check_flags` walks the parsed flags of the chosen command: a float must be finite; a number must lie in
its rule's range (:data:`RULES`, else :data:`DEFAULT_RULE`: >= 1 for counts and sizes, > 0 for periods, rates
and temperatures, below a ceiling that keeps sleeps, allocations and process counts sane). A value that breaks
its rule is a :class:`services.cli.common.ConfigError` naming the flag and the rule (one line, exit 78). Flags
whose 0 means something (a seed, an offset, a context length) say so in :data:`ZERO_MEANS`.
"""
from __future__ import annotations

import argparse
import math

from services.cli.common import ConfigError

MAX_SECONDS = 1e9        # about 31 years: any longer wait is a typo (and time.sleep overflows near 1e300)
MAX_INT = 2 ** 53
MAX_PROCESSES = 1024     # actors, workers, clients, threads on one host
ZERO_MEANS = {           # dest -> what 0 means (checked by the CLI fuzz test: an accepted 0 must be documented)
    "seed": "a seed like any other", "start_id": "actor ids start at 0", "id": "service id 0",
    "latent_offset": "the plan's first latent is executed first", "context": "no context: the prior starts fresh",
    "prior_context": "no context latents", "max_version_lag": "only data of the current version",
    "warmstart_samples": "no warm-start collection", "warmstart_steps": "no warm-start gradient steps",
    "eps_anneal_samples": "no annealing", "max_updates": "stop at once (a resume check)", "seconds": "stop at once",
    "minutes": "stop at once", "timeout": "one try, no waiting", "wait_s": "read what is there now",
    "accept_pending": "Zenoh's default", "actors": "no actors (the learner alone)",
    "max_batches": "no limit", "eps_start": "greedy from the start", "samples": "none",
    "reenact_context": "no context latents", "max_sessions": "Zenoh's default",
    "samplers": "no sampler processes: the model runs in the prior service's own process",
}
# dest -> (low, high, low inclusive?): the ranges that differ from DEFAULT_RULE
RULES: dict[str, tuple[float, float, bool]] = {
    **{name: (0, MAX_INT, True) for name in ZERO_MEANS},
    **{name: (1, MAX_PROCESSES, True) for name in ("workers", "clients", "threads")},
    "samplers": (0, MAX_PROCESSES, True),
    "actors": (0, MAX_PROCESSES, True), "max_queued": (1, 1 << 20, True),
    "envs": (1, 1 << 16, True), "envs_per_actor": (1, 1 << 16, True),
    **{name: (0, MAX_SECONDS, False) for name in ("deadline_s", "metrics_every_s", "checkpoint_every_s",
                                                  "stale_after_s", "watch", "prior_retry_s", "prior_timeout_s",
                                                  "timeout_s")},
    "seconds": (0, MAX_SECONDS, True), "minutes": (0, MAX_SECONDS / 60, True), "timeout": (0, MAX_SECONDS, True),
    "wait_s": (0, MAX_SECONDS, True), "lr": (0, 1.0, False), "eps_start": (0, 1.0, True),
    "temperature": (0, 1e3, False), "mixture_temperature": (0, 1e3, False), "poisson_lambda": (0, 1e6, False),
}
DEFAULT_INT_RULE = (1, MAX_INT, True)
DEFAULT_FLOAT_RULE = (0, 1e9, False)


def _number(value: float) -> str:
    return f"{int(value):,}" if float(value).is_integer() and abs(value) < 1e15 else f"{value:g}"


def _numeric_actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and a.type in (int, float)]


def check_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """ConfigError for the first numeric flag of ``parser`` (the chosen command's) that breaks its rule."""
    for action in _numeric_actions(parser):
        value = getattr(args, action.dest, None)
        values = value if isinstance(value, list) else [value]
        for item in values:
            if item is None or item == action.default:
                continue
            flag = max(action.option_strings, key=len)
            if isinstance(item, float) and not math.isfinite(item):
                raise ConfigError(f"{flag} must be a finite number, got {item}")
            low, high, inclusive = RULES.get(action.dest, DEFAULT_INT_RULE if action.type is int else DEFAULT_FLOAT_RULE)
            if not (low <= item if inclusive else low < item):
                raise ConfigError(f"{flag} must be {'>=' if inclusive else '>'} {_number(low)}, got {_number(item)}")
            if item > high:
                raise ConfigError(f"{flag} must be <= {_number(high)}, got {_number(item)}")


NAME_FLAGS = ("namespace", "id", "prior_name", "policy")      # text that becomes a key segment or a folder name


def check_names(args: argparse.Namespace) -> None:
    """ConfigError unless each of :data:`NAME_FLAGS` given is a plain name (one path segment, lsp_core.wire)."""
    from lsp_core.wire import NAME_PATTERN

    for dest in NAME_FLAGS:
        value = getattr(args, dest, None)
        if isinstance(value, str) and not NAME_PATTERN.fullmatch(value):
            raise ConfigError(f"--{dest.replace('_', '-')} {value[:80]!r} must be a plain name: one path segment of "
                              "letters, digits, _ . - (not starting with . or -), at most 64 characters")


def check_bus_flags(args: argparse.Namespace) -> None:
    """ConfigError for bus flags that cannot make a session: the namespace, --timeout, --zenoh-config (missing,
    or Zenoh's own parse error)."""
    if not (hasattr(args, "namespace") and hasattr(args, "mode") and hasattr(args, "zenoh_config")):
        return
    from services.bus.session import bus_config_from_args

    try:
        bus_config_from_args(args)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def check_all(cli, args: argparse.Namespace) -> None:
    """What ``lsp`` checks after parsing and before it runs a command (ConfigError for the first bad flag)."""
    parser = command_parser(cli, args)
    if parser is not None:
        check_flags(parser, args)
    check_names(args)
    check_bus_flags(args)


def command_parser(cli, args: argparse.Namespace) -> argparse.ArgumentParser | None:
    """The parser of the command ``args`` came from (``lsp <group> <command>`` or a top-level ``lsp <name>``)."""
    top = next(a for a in cli.parser._actions if isinstance(a, argparse._SubParsersAction))
    parser = top.choices.get(getattr(args, "group", None))
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None) if parser else None
    if sub is not None and getattr(args, "command", None) in sub.choices:
        return sub.choices[args.command]
    return parser
