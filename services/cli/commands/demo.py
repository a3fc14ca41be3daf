"""``lsp demo``: run every stage that exists on small defaults and say where outputs went.

Stages come from the ``DEMO_STEPS`` of the command modules (see services/cli/main.py), run in
order; each gets the parsed arguments (on which earlier steps may leave values, e.g. the
clip store path) and its output folder, and returns a summary dict.
"""
from __future__ import annotations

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
