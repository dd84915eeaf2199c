"""The package's layers (docs/pipeline.md, "The package"): a module imports only its own layer and
the layers before it, so `ls src/affordtissue` shows the architecture and no import goes upward."""

from __future__ import annotations

from test_dvc_deps import PKG, imports_of

# Earlier layers first; the top-level modules (config, constants, presets) come before all, and
# cli.py, the console command that dispatches to every layer's commands, after all.
LAYERS = ("", "io", "encoders", "data", "model", "evaluation", "inference", "pipeline", "synth", "cli.py")


def layer_of(path) -> str:
    rel = path.relative_to(PKG).parts
    return rel[0] if len(rel) > 1 or rel[0] == "cli.py" else ""


def test_no_module_imports_a_later_layer():
    upward = []
    for path in sorted(PKG.rglob("*.py")):
        mine = LAYERS.index(layer_of(path))
        for dep in imports_of(path):
            if LAYERS.index(layer_of(dep)) > mine:
                upward.append(f"{path.relative_to(PKG)} imports {dep.relative_to(PKG)}")
    order = " < ".join(name or "top" for name in LAYERS)
    assert not upward, f"imports against the layer order {order}:\n  " + "\n  ".join(upward)


def test_every_folder_of_the_package_is_a_layer():
    folders = {p.name for p in PKG.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(LAYERS) - {"", "cli.py"}


MAX_LINES = 450  # a module longer than this says in its docstring why it is one module


def test_a_long_module_says_why_it_is_one():
    import ast

    unexplained = []
    for path in sorted(PKG.rglob("*.py")):
        text = path.read_text()
        lines = text.count("\n")
        if lines > MAX_LINES and "Why one module:" not in (ast.get_docstring(ast.parse(text)) or ""):
            unexplained.append(f"{path.relative_to(PKG)} ({lines} lines)")
    assert not unexplained, (f"modules over {MAX_LINES} lines without a 'Why one module:' paragraph in their "
                             f"docstring:\n  " + "\n  ".join(unexplained))
