"""``lsp data import|stats|show`` and the demo's data step."""
from __future__ import annotations

from pathlib import Path

from services.cli.common import DATA_ENV, add_data_flag, print_json, resolve_data


def register(cli) -> None:
    p = cli.command("data", "import", cmd_import, help="import CMU AMC / exp-map / DeepMimic clips into a clip store",
                    example="lsp data import ~/cmu-mocap --out runs/data/cmu-mocap")
    p.add_argument("sources", nargs="*", help=f"files or folders (default: ${DATA_ENV})")
    p.add_argument("--out", required=True, help="clip store directory (created or merged into)")
    p.add_argument("--json", action="store_true", help="print a JSON report on the last line")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = cli.command("data", "stats", cmd_stats, help="summarise a clip store (or import raw clips first)",
                    example="lsp data stats --data runs/data/cmu-mocap --json")
    add_data_flag(p)
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")

    p = cli.command("data", "show", cmd_show, help="draw a clip: root path from above and stick figures",
                    example="lsp data show 02_01 --data runs/data/cmu-mocap --out 02_01.png")
    p.add_argument("clip_id", help="clip id as in the store's index.json, e.g. 02_01")
    add_data_flag(p)
    p.add_argument("--out", required=True, help="PNG file")


def open_store(data: str | None, cache_dir: Path | None = None):
    """A ClipStore from ``--data``/``$LSP_DATA``: a store directory, or raw clips imported once
    into ``cache_dir`` (default ``runs/data/<name>``)."""
    from lsp_core.mocap import ClipStore
    from lsp_core.mocap.importer import store_dir_for

    return ClipStore(store_dir_for(resolve_data(data), cache_dir, log=lambda msg: print(msg, flush=True)))


def cmd_import(args) -> int:
    from lsp_core.mocap.importer import import_clips

    sources = args.sources or [str(resolve_data(None))]
    report = import_clips(sources, args.out, progress=not args.no_progress)
    print(f"imported {len(report.imported)} clips into {args.out}; skipped {len(report.skipped)}")
    if args.json:
        print_json(report.to_dict())
    return 0


def cmd_stats(args) -> int:
    store = open_store(args.data)
    stats = store.stats()
    if args.json:
        print_json(stats)
    else:
        non_cmu = sum(c["provenance"] != "cmu" for c in store.clips)
        print(f"{store.path}: {stats['all_clips']} clips (as imported); default training set {stats['clips']} clips, "
              f"{stats['minutes']:.1f} min ({stats['train_clips']} train / {stats['valid_clips']} valid), by tag "
              f"{stats['by_tag']}; left out of it: {non_cmu} non-CMU, {stats['non_default_clips'] - non_cmu} duplicates")
    return 0


def cmd_show(args) -> int:
    from lsp_core.mocap.plots import plot_clip

    store = open_store(args.data)
    info = store.info(args.clip_id)
    out = plot_clip(store.qpos(args.clip_id), args.out, title=f"{info['id']} ({info['tag']}, {info['seconds']} s)")
    print(f"wrote {out}")
    return 0


def demo_data(args, out_dir: Path) -> dict:
    """Import the mocap data (once, into the store every command finds for the same ``--data``: ``runs/data/<name>``,
    or the store ``--data`` names), print its stats, draw one clip."""
    from lsp_core.mocap.plots import plot_clip

    store = open_store(getattr(args, "data", None))
    stats = store.stats()
    clip_id = store.ids(split="train")[0]
    png = plot_clip(store.qpos(clip_id), out_dir / "plots" / f"clip_{clip_id}.png", title=clip_id)
    args.store = str(store.path)
    return {"store": str(store.path), "stats": stats, "clip_plot": str(png)}


DEMO_STEPS = [(10, "mocap clip store", demo_data)]
