"""`affordtissue import-cholect50`: CholecT50 label JSON files and frame folders into a manifest
(`data.importers.cholect50`)."""

from __future__ import annotations

from affordtissue.data.importers.cholect50 import format_summary, import_cholect50


def add_arguments(parser) -> None:
    parser.add_argument("--labels", nargs="+", required=True, metavar="DIR_OR_JSON",
                        help="CholecT50 label JSON files or folders holding them")
    parser.add_argument("--frames-root", required=True, metavar="DIR",
                        help="folder holding <VIDxx>/frames (or <VIDxx>) frame folders")
    parser.add_argument("--out", default="data/cholect50/manifest.csv", help="output manifest (CSV)")
    parser.add_argument("--params", default="params.yaml",
                        help="params file: the vocabulary (importer.tools, importer.actions), and importer.cholect50 "
                             "and decode.missing_frames where the options below are not given")
    parser.add_argument("--anticipation-s", type=float, default=None,
                        help="seconds before onset that are target frames (default: importer.cholect50.anticipation_s)")
    parser.add_argument("--quiet-s", type=float, default=None,
                        help="seconds with no label of an instrument's verb before its onset; shorter label gaps "
                             "continue the action (default: importer.cholect50.quiet_s; at least --anticipation-s)")
    parser.add_argument("--missing-frames", choices=("hold", "error"), default=None,
                        help="sparse frame folders (the public snapshot keeps labelled frames only): hold (the last "
                             "earlier frame stands in; set decode.missing_frames: hold too) or error "
                             "(default: decode.missing_frames)")
    parser.add_argument("--split", nargs="+", metavar="VIDEO=SPLIT",
                        help="the case split, e.g. VID68=train VID70=val VID73=test (default: "
                             "importer.cholect50.splits; empty: the pipeline's split params assign it)")


def parse_splits(items) -> dict | None:
    """{video: split} from VIDEO=SPLIT items (None when not given)."""
    if not items:
        return None
    out = {}
    for item in items:
        video, sep, split = item.partition("=")
        if not sep or not video or not split:
            raise ValueError(f"--split {item!r}: expected VIDEO=SPLIT, e.g. VID68=train")
        out[video] = split
    return out


def run(args) -> int:
    from affordtissue.config import load_params

    params = load_params(args.params)
    imp, cfg = params.importer, params.importer.cholect50
    splits = parse_splits(args.split)
    summary = import_cholect50(
        args.labels, args.frames_root, args.out,
        anticipation_s=cfg.anticipation_s if args.anticipation_s is None else args.anticipation_s,
        quiet_s=cfg.quiet_s if args.quiet_s is None else args.quiet_s,
        missing_frames=params.decode.missing_frames if args.missing_frames is None else args.missing_frames,
        splits=dict(cfg.splits) if splits is None else splits, on_bad_label_file=cfg.on_bad_label_file,
        tools=imp.tool_names(), actions=imp.action_names(), concurrent=imp.concurrent)
    print(format_summary(summary))
    return 0
