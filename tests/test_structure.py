"""The package's structure: no import cycles (imports inside functions counted), training kept to
training, and a command line that answers --help without torch."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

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


def test_classical_match_does_not_import_torch(tmp_path):
    """The classical matcher runs on numpy (``torchfmap.classical``): a fresh process that matches
    a pair, a list of pairs and saves the functional map never loads torch."""
    import trimesh

    from torchfmap.shape import Shape, save_shape

    m = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(m.vertices) * np.array([1.0, 0.8, 0.6])
    for i, bump in enumerate((0.0, 0.1)):
        save_shape(Shape(v * (1 + bump * v[:, :1] ** 2), np.asarray(m.faces)), tmp_path / f"s{i}.off")
    (tmp_path / "pairs.txt").write_text(f"{tmp_path / 's0.off'} {tmp_path / 's1.off'}\n")
    small = "'--k-init', '10', '--k-final', '30'"
    code = (f"import sys; from torchfmap.cli import main; "
            f"rc = main(['match', r'{tmp_path / 's0.off'}', r'{tmp_path / 's1.off'}', '-o', r'{tmp_path / 'm.txt'}', "
            f"'--save-fmap', r'{tmp_path / 'C.npy'}', {small}]); "
            f"rc2 = main(['match', '--pairs', r'{tmp_path / 'pairs.txt'}', '-o', r'{tmp_path / 'out'}', {small}]); "
            "print('torch' in sys.modules, rc, rc2)")
    env = {**os.environ, "TORCHFMAP_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False 0 0", proc.stdout + proc.stderr
    assert np.load(tmp_path / "C.npy").shape == (30, 30)
    assert (tmp_path / "out" / "s0__s1.txt").exists()
