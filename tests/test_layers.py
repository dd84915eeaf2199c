"""The package's layers (docs/pipeline.md, "The package"): a module imports only its own layer and
the layers before it, so `ls src/affordtissue` shows the architecture and no import goes upward."""

from __future__ import annotations

from test_dvc_deps import PKG, imports_of

# Earlier layers first; the top-level modules (config, constants) come before all; pipeline/ is
# the command layer over the library layers, and cli.py, the table over its commands, comes last.
LAYERS = ("", "io", "encoders", "data", "model", "evaluation", "inference", "synth", "pipeline", "cli.py")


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


def test_the_import_graph_has_no_circle():
    """Function-level imports count: a circle makes two modules one unit to read and to hash."""
    graph = {p: imports_of(p) - {p} for p in PKG.rglob("*.py")}
    # A package's __init__ is imported on the way to its modules, not by their choice: leave it out.
    graph = {p: {d for d in ds if d.name != "__init__.py"} for p, ds in graph.items()}
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == "open":
                cycles.append(" -> ".join(str(p.relative_to(PKG)) for p in stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import circles:\n  " + "\n  ".join(cycles)


def test_only_the_command_layer_parses_arguments_or_reads_params_files():
    """Library layers take typed sections or plain values; argparse and params.yaml are the
    commands' (pipeline/), config.py's (which defines load_params) and cli.py's."""
    import ast

    offenders = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if rel.parts[0] in ("pipeline", "cli.py", "config.py"):
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and (node.name == "add_arguments" or node.name.endswith("_arguments")):
                offenders.append(f"{rel}: defines {node.name}")
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "load_params":
                offenders.append(f"{rel}:{node.lineno}: calls load_params")
            if isinstance(node, (ast.Import, ast.ImportFrom)) and any(a.name == "argparse" for a in node.names):
                offenders.append(f"{rel}: imports argparse")
    assert not offenders, "outside the command layer:\n  " + "\n  ".join(offenders)
