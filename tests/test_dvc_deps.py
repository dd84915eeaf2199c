"""dvc.yaml lists, for every stage, all the package code the stage runs: a stage whose code
changed must rerun (an edit to targets.py reruns train and evaluate)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "affordtissue"


def module_file(name: str) -> Path | None:
    """The file of an in-package module name (`affordtissue.x.y`), or None outside the package."""
    parts = name.split(".")
    if parts[0] != "affordtissue":
        return None
    base = PKG.joinpath(*parts[1:])
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.exists():
            return p
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[Path]:
    """In-package modules `path` imports anywhere (function-level imports included), with the
    packages that hold them (importing a.b runs a/__init__.py)."""
    tree = ast.parse(path.read_text())
    me = module_name(path).split(".") if PKG in path.parents else []
    pkg = me if path.name == "__init__.py" else me[:-1]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = pkg[:len(pkg) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            names.add(mod)
            names |= {f"{mod}.{a.name}" for a in node.names}  # `from . import x` imports module x
    out = set()
    for n in names:
        parts = n.split(".")
        for k in range(1, len(parts) + 1):  # the packages on the way
            f = module_file(".".join(parts[:k]))
            if f is not None:
                out.add(f)
    return out


def closure(start: set[Path]) -> set[Path]:
    seen, todo = set(), list(start)
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        todo += imports_of(p) - seen
    return seen


def stage_modules(cmd: str) -> set[Path]:
    """The package modules a stage's command runs: stages/<x>.py -> the cli command's module."""
    from affordtissue.cli import COMMANDS

    script = re.search(r"stages/(\w+)\.py", cmd)
    assert script, f"stage command does not run a stages/ script: {cmd}"
    text = (ROOT / "stages" / f"{script.group(1)}.py").read_text()
    command = re.search(r'main\(\["([\w-]+)"', text).group(1)
    script = ROOT / "stages" / f"{script.group(1)}.py"
    start = {module_file("affordtissue.cli"), module_file(COMMANDS[command][0])}
    return {script} | closure(start | imports_of(script))


def covered(path: Path, deps: list[str]) -> bool:
    rel = path.relative_to(ROOT).as_posix()
    return any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in deps)


def test_every_stage_lists_the_package_code_it_runs():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    missing = {}
    for name, st in stages.items():
        body = st.get("do", st)
        deps = [str(d) for d in body.get("deps", [])]
        lost = sorted(p.relative_to(ROOT).as_posix() for p in stage_modules(body["cmd"]) if not covered(p, deps))
        if lost:
            missing[name] = lost
    assert not missing, "dvc.yaml stages miss code deps:\n" + "\n".join(f"  {k}: {v}" for k, v in missing.items())


def test_the_import_walk_sees_function_level_imports():
    # train imports dvclive inside run(); evaluate imports figures inside run().
    mods = {p.name for p in closure({module_file("affordtissue.pipeline.evaluate")})}
    assert {"figures.py", "targets.py", "samples.py", "regions.py", "checkpoint.py", "decoders.py"} <= mods


def test_stage_scripts_only_call_the_cli():
    for script in sorted((ROOT / "stages").glob("*.py")):
        assert re.search(r'main\(\["[\w-]+"', script.read_text()), script


def test_the_trained_decoder_is_a_dvc_artifact_labelled_with_its_encoders():
    from dvc.repo import Repo

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    with Repo(str(ROOT)) as repo:
        art = repo.artifacts.read()["dvc.yaml"]["decoder"]
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    assert art.type == "model" and art.path in stages["train"]["outs"]
    assert art.labels == [f"text-{params['text_encoder']['name']}", f"vision-{params['vision_encoder']['name']}",
                          f"decoder-{params['decoder']}"]
    assert params["decoder"] in art.desc


def test_the_gitignore_dvc_writes_is_outside_every_directory_dep():
    # DVC writes a .gitignore beside each output it caches. Inside a directory dependency (the
    # ablate stages' data/embeddings) that git-side file would be part of the dependency's hash,
    # so a git edit to it would rerun every stage that reads the directory.
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        stages = list(repo.index.stages)
        outs = {Path(o.def_path).as_posix() for st in stages for o in st.outs if o.use_cache}
        dirs = {Path(d.def_path).as_posix() for st in stages for d in st.deps
                if any(o.startswith(Path(d.def_path).as_posix() + "/") for o in outs)}
        assert "data/embeddings" in dirs  # the case this guards
        exposed = sorted(d for d in dirs if not repo.dvcignore.is_ignored_file(str(ROOT / d / ".gitignore")))
    assert not exposed, f"add '/<dir>/.gitignore' to .dvcignore for: {exposed}"


def test_plot_fields_have_no_characters_dvcs_vega_templates_read_as_syntax():
    """`pck@0.1` in a plot field breaks the templates' transforms ('@', '.' are Vega syntax); the
    plot files name it pck_0_1, and the fields dvc.yaml plots exist in what writes them."""
    from affordtissue.evaluation.report import ablation_chart
    from affordtissue.pipeline.evaluate import pck_by_time

    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    fields = {}
    for st in stages.values():
        for entry in st.get("plots", []):
            if isinstance(entry, dict):
                for path, spec in entry.items():
                    fields[path] = [spec[k] for k in ("x", "y") if k in (spec or {})]
    assert fields["metrics/pck_by_time.csv"] == ["s_before_onset", "pck_0_1"]
    assert all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", f) for fs in fields.values() for f in fs), fields
    curve = pck_by_time([{"s_before_onset": 0.3, "pck@0.1": 1.0, "pck@0.05": 0.0}])
    assert {"s_before_onset", "pck_0_1", "pck_0_05"} <= set(curve[0])
    chart = ablation_chart({"full": {"mean": {"pck@0.1": 0.5, "dice": 0.2, "assd": 9.0}, "std": {"pck@0.1": 0.01}}})
    assert set(fields["reports/ablations.csv"]) <= set(chart.splitlines()[0].split(","))
