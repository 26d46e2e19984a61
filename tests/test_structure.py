"""The package's structure: no import cycles (imports inside functions counted), training kept to
training, and a command line that answers --help without torch."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "torchfmap"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """Module → the torchfmap modules it imports anywhere in its file (functions and
    ``TYPE_CHECKING`` blocks included); ``from . import x`` counts as importing ``pkg.x``."""
    modules = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        out: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names if a.name.startswith("torchfmap")}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("torchfmap"):
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    out.add(sub if sub in modules else target)
        graph[name] = {m for m in out if m in modules and m != name}
    return graph


def test_no_import_cycles():
    graph = _imports()
    # Importing a submodule runs its packages' __init__ first; the lazy top-level __init__ imports nothing.
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_only_training_and_the_cli_import_training():
    offenders = {m for m, deps in _imports().items()
                 if any(d == "torchfmap.training" or d.startswith("torchfmap.training.") for d in deps)
                 and not (m.startswith("torchfmap.training") or m == "torchfmap.cli")}
    assert not offenders, offenders


def test_help_does_not_import_torch():
    code = ("import sys; from torchfmap.cli import main; rc = main(['match', '--help']); rc2 = main(['match']); "
            "rc3 = main(['match', 'a.off', 'b.off', '-o', 'm.txt', '--model', 'pretrained', '--w-lap', '0']); "
            "print('torch' in sys.modules, rc, rc2, rc3)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip().splitlines()[-1] == "False 0 2 2"  # help, a usage error, an option refused
    assert "--w-lap applies to the classical pipeline" in proc.stderr
