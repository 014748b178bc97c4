"""The scene tool: `python -m sim.scenes info|render|prompt GLOB` summarises, rasterises or prompts scenes."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from magnified.config import Config, add_config_args, config_from_args
from magnified.errors import add_debug_flag, run_command
from magnified.types.scene import Scene
from sim.scenes.tfrecord import BadRecords
from sim.scenes.womd import SceneDataset, check_kept, iter_scenes, resolve_paths
from magnified.inputs.raster import render
from magnified.inputs.prompt import build_prompt


def summarize(scene: Scene) -> dict:
    """The `info --json` object of one scene (docs/design.md)."""
    return {"scenario_id": scene.scenario_id, "num_tracks": scene.tracks.num_objects,
            "num_map_features": len(scene.roadgraph.features), "sdc_track_index": scene.sdc_index,
            "num_steps": scene.num_steps, "current_time_index": scene.current_time_index}


def format_table(rows: list[dict], num_files: int, num_skipped: int = 0) -> str:
    """A readable table of `summarize` rows with a total line."""
    head = ("#", "scenario_id", "tracks", "map_features", "sdc", "steps", "current")
    keys = ("scenario_id", "num_tracks", "num_map_features", "sdc_track_index", "num_steps", "current_time_index")
    cells = [head] + [(str(i),) + tuple(str(r[k]) for k in keys) for i, r in enumerate(rows)]
    widths = [max(len(c[j]) for c in cells) for j in range(len(head))]
    lines = ["  ".join(c[j].ljust(widths[j]) if j == 1 else c[j].rjust(widths[j]) for j in range(len(head)))
             for c in cells]
    total = (f"total: {len(rows)} scenes, {sum(r['num_tracks'] for r in rows)} tracks, "
             f"{sum(r['num_map_features'] for r in rows)} map features in {num_files} files")
    if num_skipped:
        total += f" ({num_skipped} bad records skipped)"
    return "\n".join(lines + [total])


def cmd_info(args: argparse.Namespace, cfg: Config) -> int:
    bad = BadRecords()
    skip = args.skip_bad or cfg.data.skip_bad_records
    paths = resolve_paths(args.glob)
    rows = [summarize(s) for s in iter_scenes(paths, skip_bad=skip, bad=bad)]
    if skip:
        check_kept(len(rows), bad, paths)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(format_table(rows, len(paths), bad.count))
    return 0


def _scene_at(args: argparse.Namespace, cfg: Config) -> Scene:
    return SceneDataset(args.glob, skip_bad=args.skip_bad or cfg.data.skip_bad_records)[args.index]


def cmd_render(args: argparse.Namespace, cfg: Config) -> int:
    import cv2


    image = render(_scene_at(args, cfg), cfg.raster)  # (H, W, 3) uint8, RGB
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), image[..., ::-1]):  # cv2 writes BGR
        raise OSError(f"could not write {out}")
    print(f"wrote {out} ({image.shape[1]}x{image.shape[0]})")
    return 0


def cmd_prompt(args: argparse.Namespace, cfg: Config) -> int:

    prompt = build_prompt(_scene_at(args, cfg), cfg.prompt)
    print(prompt)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim.scenes", description=__doc__.split(": ", 1)[1])
    sub = parser.add_subparsers(dest="command", required=True, metavar="{info,render,prompt}")

    def command(name: str, help: str, func) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help)
        p.add_argument("glob", metavar="GLOB", nargs="+",
                       help="scene shards: globs, directories or TFRecord files (several allowed)")
        p.add_argument("--skip-bad", action="store_true",
                       help="skip and count corrupt records instead of failing (also data.skip_bad_records)")
        add_config_args(p)
        add_debug_flag(p)
        p.set_defaults(func=func)
        return p

    info = command("info", "summarise every scene: id, tracks, map features, SDC index, steps", cmd_info)
    info.add_argument("--json", action="store_true", help="print a JSON list with one object per scene")
    for name, help, func in (("render", "write one scene's model raster as a PNG", cmd_render),
                             ("prompt", "print one scene's model prompt", cmd_prompt)):
        p = command(name, help, func)
        p.add_argument("--index", type=int, required=True, metavar="I",
                       help="scene index across the sorted shards (negative counts from the end)")
        if name == "render":
            p.add_argument("--out", required=True, metavar="PNG", help="output PNG path")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args, config_from_args(args))
    except IndexError as e:  # --index past the end
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(run_command(main))
