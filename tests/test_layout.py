"""The shape of server/ (docs/DESIGN.md): its packages import only the packages below them,
and the answering process never loads torch."""

import ast
import subprocess
import sys
from pathlib import Path

SERVER = Path(__file__).resolve().parents[1] / "server"

# Top to bottom: a package may import itself and what is below it, never what is above, nor
# a sibling of its own layer (each algorithm's package stands alone: learning/ picks one).
LAYERS = [
    ("serving",),
    ("service",),
    ("brains",),
    ("learning",),
    ("learning.dqn", "learning.ppo"),
    ("learning.shared",),
    ("storage",),
    ("common",),
]
RANK = {package: rank for rank, layer in enumerate(LAYERS) for package in layer}


def package_of(module: str) -> str | None:
    """``server.learning.dqn.qnet`` -> ``learning.dqn``; None for ``server`` itself."""
    parts = module.split(".")[1:-1]
    return ".".join(parts) or None


def imported(path: Path) -> set[str]:
    """The server modules ``path`` imports, at module level or inside functions alike."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in names if name.startswith("server.")}


def test_every_module_is_in_a_package_of_the_layers():
    loose = [p.name for p in SERVER.glob("*.py") if p.name not in ("__init__.py", "__main__.py")]
    assert loose == []
    packages = {
        ".".join(p.parent.relative_to(SERVER).parts)
        for p in SERVER.rglob("*.py")
        if p.parent != SERVER
    }
    assert packages == set(RANK)


def test_imports_run_down_the_layers_only():
    wrong = []
    for path in SERVER.rglob("*.py"):
        module = "server." + ".".join(path.relative_to(SERVER).with_suffix("").parts)
        mine = package_of(module)
        if mine is None:
            continue
        for name in imported(path):
            # ``from server.x import y`` names y: the package is x's when x is a package.
            target = next(
                (layer for layer in sorted(RANK, key=len, reverse=True)
                 if name.startswith(f"server.{layer}.")),
                None,
            )  # fmt: skip
            if target is None:
                continue  # server itself: its version and name
            if RANK[target] < RANK[mine] or (RANK[target] == RANK[mine] and target != mine):
                wrong.append(f"{module} imports {name}")
    assert wrong == []


def test_the_answering_process_loads_no_torch():
    """Everything the engine's own process imports, its app, its Ray gateway and the
    command line, leaves torch to the training processes."""
    probe = (
        "import sys\n"
        "import server.serving.cli, server.serving.app, server.service.cluster\n"
        "import server.service.supervisor, server.brains.registry\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True
    )
    assert done.stdout.strip() == "[]", done.stdout
