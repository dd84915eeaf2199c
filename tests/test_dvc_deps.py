"""dvc.yaml lists, for every stage, exactly the package code the stage runs: a stage whose code
changed must rerun (an edit to targets.py reruns train and evaluate), and one whose code did not
change must not (an edit to the report's HTML reruns no training)."""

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
    """The files a stage's command runs: its stages/<x>.py script and that script's import
    closure in the package (the script imports its pipeline/ module and cli.run_command)."""
    script = re.search(r"stages/(\w+)\.py", cmd)
    assert script, f"stage command does not run a stages/ script: {cmd}"
    script = ROOT / "stages" / f"{script.group(1)}.py"
    return {script} | closure(imports_of(script))


def listed_files(deps: list[str]) -> set[Path]:
    """The code files a stage's deps name: stages/ scripts and package files, folders expanded."""
    out = set()
    for d in deps:
        path = ROOT / d
        if not (d.startswith("src/") or d.startswith("stages/")):
            continue
        out |= set(path.rglob("*.py")) if path.is_dir() else {path}
    return out


def code_deps_mismatch(dvc_yaml: Path = ROOT / "dvc.yaml") -> dict:
    """{stage: {"missing": [...], "extra": [...]}} for every stage whose code deps differ from the
    files its command imports."""
    stages = yaml.safe_load(dvc_yaml.read_text())["stages"]
    out = {}
    for name, st in stages.items():
        body = st.get("do", st)
        runs = stage_modules(body["cmd"])
        listed = listed_files([str(d) for d in body.get("deps", [])])
        missing = sorted(p.relative_to(ROOT).as_posix() for p in runs - listed)
        extra = sorted(p.relative_to(ROOT).as_posix() for p in listed - runs)
        if missing or extra:
            out[name] = {"missing": missing, "extra": extra}
    return out


def test_every_stage_lists_exactly_the_code_it_runs():
    """No module listed that the stage does not import (an edit to it would rerun the stage for
    nothing), and none it imports missing (an edit to it would leave a stale output)."""
    bad = code_deps_mismatch()
    assert not bad, "dvc.yaml code deps differ from the stages' imports:\n" + "\n".join(
        f"  {k}: missing {v['missing']}, not imported {v['extra']}" for k, v in bad.items())


def test_the_deps_check_fails_on_a_missing_and_on_an_extra_dep(tmp_path):
    doc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    deps = doc["stages"]["train"]["deps"]
    deps.remove("src/affordtissue/model/decoders.py")
    deps.append("src/affordtissue/evaluation/html.py")
    broken = tmp_path / "dvc.yaml"
    broken.write_text(yaml.safe_dump(doc))
    bad = code_deps_mismatch(broken)
    assert bad["train"] == {"missing": ["src/affordtissue/model/decoders.py"],
                            "extra": ["src/affordtissue/evaluation/html.py"]}


def test_the_import_walk_sees_function_level_imports():
    # train imports dvclive inside run(); evaluate imports figures inside run().
    mods = {p.name for p in closure({module_file("affordtissue.pipeline.evaluate")})}
    assert {"figures.py", "targets.py", "samples.py", "regions.py", "checkpoint.py", "decoders.py"} <= mods


def test_stage_scripts_run_their_own_pipeline_module():
    from affordtissue.cli import COMMANDS

    for script in sorted((ROOT / "stages").glob("*.py")):
        text = script.read_text()
        m = re.search(r'run_command\("([\w-]+)", (\w+), ', text)
        assert m, script
        assert f"from affordtissue.pipeline import {m.group(2)}" in text and COMMANDS[m.group(1)][0] == m.group(2), script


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
