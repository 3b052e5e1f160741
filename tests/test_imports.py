import subprocess
import sys


def test_controllers_import_no_web_or_db():
    code = ("import sys, controllers, controllers.reproduction; "
            "bad = [m for m in ('fastapi', 'viser', 'sqlite3', 'uvicorn', 'matplotlib') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_import_in_the_packages_resolves():
    """Imports inside functions run only when their branch does (a viewer drawing a live
    run, a replay): a name that moved with a refactor fails here, not in front of a subject.
    Every ``from x import y`` in the three packages, at any depth, must name a real module
    and attribute."""
    import ast
    import importlib
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    bad = []
    for pkg_dir in ("controllers", "study", "app"):
        for path in sorted((root / pkg_dir).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            package = module if parts[-1] == "__init__" else module.rpartition(".")[0]
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                name = (importlib.util.resolve_name("." * node.level + (node.module or ""),
                                                    package) if node.level else node.module)
                try:
                    target = importlib.import_module(name)
                except ImportError as exc:
                    bad.append(f"{path.name}:{node.lineno} {name}: {exc}")
                    continue
                for alias in node.names:
                    if alias.name == "*" or hasattr(target, alias.name):
                        continue
                    try:
                        importlib.import_module(f"{name}.{alias.name}")
                    except ImportError:
                        bad.append(f"{path.name}:{node.lineno} {name}.{alias.name} is missing")
    assert not bad, bad
