"""The package's layers import downwards only (DESIGN.md): a module that imports from a layer above
its own, or a sibling it must not know, fails here. Every import is read from the source, function-level
ones included."""

import ast
from pathlib import Path

import tvaudit

SRC = Path(tvaudit.__file__).parent
HELPERS = {"errors", "files", "provenance", "paths", "threads", "refs", "observations"}  # below every layer
BELOW = {
    "weights": set(),
    "vectors": {"weights"},
    "policies": {"weights", "vectors"},  # a policy declares what it reads; it knows no env
    "envs": set(),
    "rollout": {"weights", "vectors", "policies", "envs"},
    "training": {"weights", "vectors", "policies", "envs", "rollout"},
    "bank": {"weights", "vectors", "policies", "envs", "rollout", "training"},
    "stats": set(),  # reads cells only
    "report": {"stats"},  # reads summaries only
    "audit": {"weights", "vectors", "policies", "envs", "rollout", "training", "bank", "stats", "report"},
    "diagnostics": {"weights", "vectors", "policies", "envs", "rollout", "training", "bank", "stats", "report",
                    "audit"},  # reads a run directory's plan and store
}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "tvaudit" and len(parts) > 1 else None


def _imports(path: Path) -> list[tuple[int, str]]:
    module = "tvaudit." + ".".join(path.relative_to(SRC).with_suffix("").parts)
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = module.split(".")[: -node.level]
                out.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
            elif node.module:
                out.append((node.lineno, node.module))
    return out


def violations() -> list[str]:
    found = []
    for path in sorted(SRC.rglob("*.py")):
        own = _layer("tvaudit." + ".".join(path.relative_to(SRC).with_suffix("").parts))
        if own not in BELOW:
            continue  # cli (the top) and the helpers
        for line, target in _imports(path):
            layer = _layer(target)
            if layer is None or layer == own or layer in HELPERS or layer in BELOW[own]:
                continue
            found.append(f"{path.relative_to(SRC)}:{line} ({own}) imports {target} ({layer})")
    return found


def test_no_module_imports_from_a_layer_above_its_own():
    assert violations() == []


def test_the_check_sees_a_violation(tmp_path, monkeypatch):
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "bad.py").write_text("def f():\n    from tvaudit.envs.metaworld import MetaWorldBackend\n")
    monkeypatch.setattr("test_layers.SRC", tmp_path)
    assert violations() == ["report/bad.py:2 (report) imports tvaudit.envs.metaworld (envs)"]
