"""``lsp demo``: run every stage that exists on small defaults and say where outputs went.

Stages come from the ``DEMO_STEPS`` of the command modules (see services/cli/main.py), run in
order; each gets the parsed arguments (on which earlier steps may leave values, e.g. the
clip store path) and its output folder, and returns a summary dict.
"""
from __future__ import annotations

import contextlib
import sys
import threading
import time
import traceback
from pathlib import Path

from services.cli.common import add_data_flag, print_json


def register(cli) -> None:
    p = cli.top("demo", cmd_demo, help="run the whole pipeline on small defaults (minutes on 2 cores)",
                example="lsp demo --data ../shared/data/mocap --run-dir runs/demo")
    add_data_flag(p, help="mocap folder (CMU .amc files) or clip store (default: $LSP_DATA)")
    p.add_argument("--run-dir", "--out", dest="run_dir", default="runs/demo", metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of every step (models, episodes, training, planning)")
    p.add_argument("--only", default=None, help="comma-separated step titles (substring match) to run (default: all)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: every stage, each training budget at a quarter (what CI runs; default: off)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")


PROGRESS_EVERY_S = 10.0   # with output not a terminal, a running stage says how far it got at least this often


def _newest_step(out_dir: Path, since: float) -> str:
    """``, step N (RUN/metrics.jsonl)`` of the metrics file under ``out_dir`` written last since ``since``, else ""."""
    import json

    files = [f for f in out_dir.rglob("metrics.jsonl") if f.stat().st_mtime >= since]
    if not files:
        return ""
    newest = max(files, key=lambda f: f.stat().st_mtime)
    with open(newest, "rb") as f:
        f.seek(max(0, f.seek(0, 2) - 4096))
        lines = f.read().decode("utf-8", "replace").strip().splitlines()
    try:
        row = json.loads(lines[-1])
    except (IndexError, ValueError):
        return ""
    step = row.get("step", row.get("learner/updates"))
    return "" if step is None else f", step {step:g} ({newest.relative_to(out_dir)})"


@contextlib.contextmanager
def progress_lines(title: str, out_dir: Path, every_s: float = PROGRESS_EVERY_S, enabled: bool | None = None):
    """While the block runs, print ``.. TITLE: still running, N s[, step S (file)]`` every ``every_s`` seconds
    (default on when stdout is not a terminal, where no progress bar shows)."""
    enabled = (not sys.stdout.isatty()) if enabled is None else enabled
    done = threading.Event()
    start, wall_start = time.monotonic(), time.time()

    def beat() -> None:
        while not done.wait(every_s):
            print(f".. {title}: still running, {time.monotonic() - start:.0f} s{_newest_step(out_dir, wall_start)}",
                  flush=True)
    thread = threading.Thread(target=beat, daemon=True, name="demo-progress")
    if enabled:
        thread.start()
    try:
        yield
    finally:
        done.set()
        if enabled:
            thread.join()


def cmd_demo(args) -> int:
    from lsp_core.runio import write_json

    out_dir = Path(args.run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = args._cli.demo_steps
    if args.only:
        wanted = [w.strip() for w in args.only.split(",")]
        steps = [s for s in steps if s[0] == 10 or any(w in s[1] for w in wanted)]
    summary: dict = {"out": str(out_dir.resolve()), "steps": {}}
    status = 0
    for index, (_, title, fn) in enumerate(steps, 1):
        print(f"\n== [{index}/{len(steps)}] {title} ==", flush=True)
        start = time.time()
        try:
            with progress_lines(title, out_dir):
                result = fn(args, out_dir)
        except Exception as exc:  # report and stop: later stages build on earlier ones
            traceback.print_exc()
            summary["steps"][title] = {"error": f"{type(exc).__name__}: {exc}"}
            status = 1
            break
        result = dict(result or {})
        result["seconds"] = round(time.time() - start, 1)
        summary["steps"][title] = result
        print(f"-- {title}: done in {result['seconds']} s", flush=True)
    write_json(out_dir / "summary.json", summary)
    print(f"\ndemo outputs are in {out_dir.resolve()} (summary.json lists every file)")
    for title, result in summary["steps"].items():
        files = {k: v for k, v in result.items() if isinstance(v, str) and ("/" in v)}
        print(f"  {title}: " + (", ".join(f"{k}={v}" for k, v in files.items()) or str(result.get("error", "ok"))))
    if args.json:
        print_json(summary)
    return status
