"""`affordtissue` console command: a table over the command layer, pipeline/.

Each command is a module of pipeline/ exposing `add_arguments(parser)` and `run(args)` (or
`add_<command>_arguments` / `run_<command>` where one module holds two commands); modules are
imported only when their command runs, so `--help` stays fast. A DVC stage's script imports its
module itself and calls `run_command` (stages/<stage>.py).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback
from pathlib import Path

from affordtissue.io.cores import process_threads

# name -> (module of pipeline/, one-line help)
COMMANDS = {
    "synthesize": ("synthesize", "render the seeded synthetic cholecystectomy benchmark as the AffordTissue annotation contract (index, clip JSONs, mp4 videos)"),
    "import": ("ingest", "read the data source params name (the AffordTissue contract, CholecT50 labels or a manifest) into the manifest decode reads, and its contact sheet"),
    "decode": ("decode", "decode a manifest's clips into model-ready samples, targets and augmented views (one HDF5 store)"),
    "embed-text": ("embed", "run a frozen text encoder once over every prompt into a Zarr store"),
    "embed-video": ("embed", "run a frozen video encoder once over every decoded sample into a sharded Zarr store"),
    "train": ("train", "train the decoder on the cached embeddings; the checkpoint as safetensors"),
    "evaluate": ("evaluate", "score a checkpoint on the test split: metrics JSON, per-frame results, figure grid"),
    "monitor": ("monitor", "score the safety monitor on the test events and the veering clips, the predictor run live"),
    "baselines": ("baselines", "score the per-pair prior and the centre prior with the same metrics"),
    "score-external": ("score_external", "score an external model's polygons, masks or points (paper protocol for Molmo/Qwen/SAM3)"),
    "ablate": ("ablate", "train and score one ablation variant and seed on the shared caches"),
    "report": ("report", "write reports/results.md and reports/ablations.md next to the paper's tables, and the self-contained page reports/index.html"),
    "predict": ("predict", "heatmaps, region polygons and an overlay for a video + tool + action from a checkpoint"),
    "veers": ("veers", "render the monitor demo's veering clips (one per pair) that the monitor stage scores the safety monitor on"),
    "monitor-demo": ("monitor_demo", "run the safety monitor on a synthetic clip where the tool heads for the wrong tissue"),
    "fetch-weights": ("fetch_weights", "download the pretrained encoder weights the params name (torchvision Kinetics, SigLIP 2) into their caches"),
    "exp-preset": ("exp_preset", "run a checked-in configuration (presets/<name>.yaml, e.g. the paper's) as one `dvc exp run`"),
    "import-cholect50": ("import_cholect50", "turn CholecT50 label JSON files and frame folders into a manifest"),
    "lovo": ("lovo", "leave-one-video-out on CholecT50: per held-out video train on the others, score it and the priors"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="affordtissue",
        description="AffordTissue: predict where on the tissue a tool will act, before the action starts.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, description=help_, add_help=False)
    return parser


# Errors that are the input's fault, not the program's: the command prints their message on one
# line (they name the file, row, field or key) and exits 2; `-v` shows the traceback too. They are
# the error classes the package defines, and these when the package itself raised them (a
# ValueError from deep inside a library is a bug to report, and keeps its traceback).
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
               PermissionError)
PACKAGE_DIR = str(Path(__file__).resolve().parent)


def is_user_error(e: BaseException) -> bool:
    if type(e).__module__.split(".")[0] == "affordtissue":
        return True
    if not isinstance(e, USER_ERRORS) or e.__traceback__ is None:
        return False
    raised_in = traceback.extract_tb(e.__traceback__)[-1].filename
    return str(Path(raised_in).resolve()).startswith(PACKAGE_DIR)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Parse the command name first, then let the command's module define its own arguments.
    known, rest = build_parser().parse_known_args(argv)
    module = importlib.import_module(f"affordtissue.pipeline.{COMMANDS[known.command][0]}")
    return run_command(known.command, module, rest, verbose=known.verbose)


def run_command(command: str, module, argv: list[str], verbose: bool = False) -> int:
    """Parse `argv` with the command's arguments and run it: an input error is one line on
    stderr and exit status 2 (`verbose` adds the traceback)."""
    help_ = COMMANDS[command][1]
    sub = argparse.ArgumentParser(prog=f"affordtissue {command}", description=help_)
    adder = getattr(module, f"add_{command.replace('-', '_')}_arguments", None) or module.add_arguments
    runner = getattr(module, f"run_{command.replace('-', '_')}", None) or module.run
    adder(sub)
    args = sub.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    torch = sys.modules.get("torch")  # commands that compute import it with their module
    if torch is not None and (threads := process_threads()) is not None:
        torch.set_num_threads(threads)
    try:
        return int(runner(args) or 0)
    except Exception as e:
        if not is_user_error(e):
            raise
        if verbose:
            traceback.print_exc()
        print(f"affordtissue {command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
