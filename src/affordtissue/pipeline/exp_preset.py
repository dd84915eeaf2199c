"""`affordtissue exp-preset NAME`: a checked-in configuration as one DVC experiment.

A preset (`presets/<name>.yaml` in the project, or a path) is a flat mapping of dotted params keys
to values, as `dvc exp run -S` takes them. The command checks the preset against params.yaml
(`config.apply_overrides`: unknown keys and bad values are refused before anything runs), then
runs `dvc exp run -n <name> -S key=value ...` with any further `-S` after the preset's (a later
`-S` of the same key wins; `-S '~key'` removes a key, as Hydra's grammar does: a variant or a
store the run should leave out); `--queue` queues it instead (`dvc queue start`). `--dry-run` prints
the command instead.
"""

from __future__ import annotations

import argparse
import logging
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from affordtissue.config import (
    ConfigError,
    apply_overrides,
    load_params,
    thaw,
    validate,
)

log = logging.getLogger(__name__)

PLAIN = re.compile(r"[A-Za-z_][A-Za-z0-9_./-]*")
WORDS = {"true", "false", "null", "none", "nan", "inf"}


def load_preset(name: str, root: str | Path = ".") -> tuple[Path, dict]:
    """(path, {dotted key: value}) of preset `name` (presets/<name>.yaml under `root`, or a path)."""
    path = Path(name)
    if not path.suffix:
        path = Path(root) / "presets" / f"{name}.yaml"
    if not path.exists():
        have = sorted(p.stem for p in (Path(root) / "presets").glob("*.yaml"))
        raise FileNotFoundError(f"preset {name!r} not found ({path}); presets here: {have}")
    doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    if not isinstance(doc, dict) or not doc:
        raise ConfigError(f"{path}: a preset is a mapping of dotted params keys to values")
    return path, doc


def hydra_value(v) -> str:
    """A value in the override grammar `dvc exp run -S` parses (Hydra's)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        if PLAIN.fullmatch(v) and v.lower() not in WORDS:
            return v
        return "'" + v.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(hydra_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{hydra_value(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"preset value {v!r}: not a YAML scalar, list or mapping")


def merged(params: dict, dotted: str, value):
    """`value` as `dvc exp run -S` applies it at `dotted`: a mapping given for a mapping is merged
    into it (key by key, recursively; OmegaConf's merge), anything else replaces it."""
    node = params
    for k in dotted.split("."):
        node = node.get(k) if isinstance(node, dict) else None
    if not (isinstance(value, dict) and isinstance(node, dict)):
        return value
    out = dict(node)
    for k, v in value.items():
        out[k] = merged(node, k, v) if isinstance(v, dict) and isinstance(node.get(k), dict) else v
    return out


def with_keys(params, dotted) -> dict:
    """A plain copy of params where each dotted key's last part exists: a key that `-S ++key=...`
    adds to a mapping (a new ablation variant, a case split) is added here as None, so the
    overrides can be checked as DVC will apply them."""
    out = thaw(params)
    for key in dotted:
        *head, last = key.split(".")
        node = out
        for k in head:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict) and last not in node:
            node[last] = None
    return out


def preset_command(name: str, params_path="params.yaml", extra_sets=(), dvc_args=(), dvc: str = "dvc") -> list[str]:
    """The `dvc exp run` command of a preset, checked against params (ConfigError naming the key)."""
    path, overrides = load_preset(name, Path(params_path).parent)
    sets = dict(overrides)
    added = set(overrides)  # the command below sets the preset's keys with `++`
    removed = []
    for item in extra_sets:
        if item.startswith("~"):  # Hydra's deletion: `~key` (or `~key=value`)
            removed.append(item[1:].partition("=")[0])
            continue
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"-S {item!r}: expected key=value")
        if key.startswith("++"):
            key = key[2:]
            added.add(key)
        sets[key] = yaml.safe_load(value)
    try:
        base = with_keys(load_params(params_path), added)
        applied = apply_overrides(base, {k: merged(base, k, v) for k, v in sets.items()}, validate_result=False)
        for key in removed:
            *head, last = key.split(".")
            node = applied
            for k in head:
                node = node.get(k) if isinstance(node, dict) else None
            if not isinstance(node, dict) or last not in node:
                raise ConfigError(f"-S '~{key}': no such key to remove")
            del node[last]
        validate(applied, cross=False)
    except ConfigError as e:
        raise ConfigError(f"preset {path}: {e}") from None
    cmd = [dvc, "exp", "run", "-n", Path(name).stem, *dvc_args]
    for key, value in overrides.items():
        # `++`: set, adding keys a mapping does not have yet (a new ablation variant)
        cmd += ["-S", f"++{key}={hydra_value(value)}"]
    for item in extra_sets:
        cmd += ["-S", item]
    return cmd


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", help="preset: presets/<name>.yaml (e.g. paper), or a path to one")
    p.add_argument("--params", default="params.yaml")
    p.add_argument("-S", "--set-param", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="a further override after the preset's (a later one of the same key wins)")
    p.add_argument("--queue", action="store_true", help="queue the experiment (dvc exp run --queue)")
    p.add_argument("--dry-run", action="store_true", help="print the dvc command, run nothing")


def dvc_executable() -> str:
    """The dvc beside this Python (the project's virtual environment), else the one on PATH."""
    here = Path(sys.executable).with_name("dvc")
    return str(here) if here.exists() else (shutil.which("dvc") or "dvc")


def run(args) -> int:
    dvc_args = ["--queue"] if args.queue else []
    cmd = preset_command(args.name, args.params, args.sets, dvc_args, "dvc" if args.dry_run else dvc_executable())
    if args.dry_run:
        print(shlex.join(cmd))
        return 0
    log.info("running %s", shlex.join(cmd))
    return subprocess.call(cmd)
