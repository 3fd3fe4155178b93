"""The package's layers import downwards only (DESIGN.md): a module that imports from a layer above
its own, or a sibling it must not know, fails here. Every import is read from the source, function-level
and TYPE_CHECKING ones included.

Between layers: BELOW. Inside a layer: INSIDE, a table of rules for the plug-in families DESIGN.md
names (entry kinds, diagnostics, removal methods, vector operators, env backends, policy adapters) and
for each contract's base module: a plug-in imports its contract and the helpers its rule names, never
the runner that drives it nor another plug-in; a base module imports no sibling but the helpers it
names; generic code knows no plug-in by name."""

import ast
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path

import pytest

import tvaudit

SRC = Path(tvaudit.__file__).parent
HELPERS = {"errors", "files", "provenance", "paths", "rundir", "threads", "refs", "observations"}  # below every layer
BELOW = {
    "weights": set(),
    "vectors": {"weights"},
    "policies": {"weights", "vectors"},  # a policy declares what it reads; it knows no env
    "envs": set(),
    "rollout": {"weights", "vectors", "policies", "envs"},
    "training": {"weights", "vectors", "policies", "envs", "rollout"},
    "bank": {"weights", "vectors", "policies", "envs", "rollout", "training", "stats"},
    "stats": set(),  # reads cells only
    "report": {"stats"},  # reads summaries only
    "audit": {"weights", "vectors", "policies", "envs", "rollout", "training", "bank", "stats", "report"},
    "diagnostics": {"weights", "vectors", "policies", "envs", "rollout", "training", "bank", "stats", "report",
                    "audit"},  # reads a run directory's plan and store
    "pipeline": {"weights", "vectors", "policies", "envs", "rollout", "training", "bank", "stats", "report",
                 "audit", "diagnostics"},  # audit, diagnose, report: what the CLI and the Python API call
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


# inside a layer ----------------------------------------------------------------------------------------------
# A module is named by its path inside its layer without ".py" ("kinds/seeds"; a package's own module is
# "kinds/__init__"); patterns are fnmatch globs over those names ("*" also crosses "/").
@dataclass(frozen=True)
class Inside:
    """In `layer`, the modules matching `modules` (less those matching `unless`) import none of the
    layer's modules matching `refuses`, except those matching `allows`."""

    name: str
    layer: str
    modules: tuple[str, ...]
    refuses: tuple[str, ...]
    allows: tuple[str, ...] = ()
    unless: tuple[str, ...] = ()
    why: str = ""


# each contract's base module, and the siblings it may type against (test_every_base_module_has_a_rule)
BASES = {
    "audit": ("kinds/base", ("context",)),  # a kind is planned and summarized with a Context
    "diagnostics": ("base", ("inputs", "data", "view")),  # the probe inputs and the run view, not the runner
    "envs": ("base", ()),
    "policies": ("base", ()),
    "training": ("removal/base", ("removal/rules",)),
}
DIAGNOSTIC_HELPERS = ("base", "inputs", "data", "view", "figures", "statistics")
KIND_HELPERS = ("kinds/__init__", "kinds/base", "kinds/trained", "kinds/variant_probe")  # the registry, shared bases
REMOVAL_HELPERS = ("removal/__init__", "removal/base", "removal/rules", "removal/data")
OPERATORS = ("compose", "dare", "negate", "project", "random", "replace", "ties")  # vectors/registry._load_all's
STATS_PIECES = ("cells", "intervals", "retention", "taxonomy", "inference")  # pure arithmetic over cells

INSIDE = [
    *(Inside(f"{layer} base", layer, (base,), ("*",), allows, why="the base of a plug-in contract imports no "
             "sibling but the helpers it names (never the runner that uses the contract)")
      for layer, (base, allows) in BASES.items()),
    Inside("diagnostic", "diagnostics", ("*",), ("*",), DIAGNOSTIC_HELPERS,
           unless=("__init__", "run", *DIAGNOSTIC_HELPERS),
           why="a diagnostic is one module: it imports its contract and the helpers, neither the runner (run.py) "
               "nor another diagnostic (one that needs another's result declares it in `after`)"),
    Inside("diagnostics helper", "diagnostics", DIAGNOSTIC_HELPERS[1:], ("*",), DIAGNOSTIC_HELPERS[1:],
           why="the diagnostics' helpers sit below every probe and the runner"),
    Inside("entry kind", "audit", ("kinds/*",), ("*",), (*KIND_HELPERS, "alpha_star"), unless=KIND_HELPERS,
           why="an entry kind is one module plus its registry line: it builds on the kinds' base and shared "
               "bases, and imports neither the planner, runner or writer that use it nor another kind"),
    Inside("shared kind base", "audit", KIND_HELPERS[2:], ("*",), ("kinds/base", "alpha_star"),
           why="the kinds' shared bases know the kinds' base only"),
    Inside("generic audit code", "audit", ("*",), ("kinds/*",), ("kinds/__init__", "kinds/base"),
           unless=("kinds/*",),
           why="generic code knows no kind by name: it reaches the kinds through the registry and their base "
               "(a kind that needs more declares it on its Entry)"),
    Inside("removal method", "training", ("removal/*",), ("*",), REMOVAL_HELPERS,
           unless=(*REMOVAL_HELPERS, "removal/loop"),
           why="a removal method is one module: it registers itself on the contract; the loop runs it"),
    Inside("vector operator", "vectors", OPERATORS, ("*",), ("registry", "linear", "gram", "blocks", "spec"),
           why="one operator per file behind the registry: an operator builds on the registry's types and the "
               "shared arithmetic, never on another operator or on apply (which runs it)"),
    Inside("metaworld backend", "envs", ("metaworld*",), ("libero*",), why="a backend knows no other backend"),
    Inside("libero backend", "envs", ("libero*",), ("metaworld*",), why="a backend knows no other backend"),
    Inside("policy adapter", "policies", ("adapters/*",), ("*",), ("base", "adapters/__init__"),
           unless=("adapters/__init__",), why="an adapter maps a foreign policy onto the contract only"),
    Inside("stats piece", "stats", STATS_PIECES, ("summary", "tally", "schema"),
           why="the pure pieces do not know the summary that composes them"),
]


def _name(path: Path, root: Path) -> str:
    """`path`'s module name inside its layer: src/tvaudit/audit/kinds/seeds.py -> kinds/seeds."""
    return "/".join(path.relative_to(root).with_suffix("").parts[1:])


def _is_module(module: str, root: Path) -> bool:
    path = root.joinpath(*module.split(".")[1:])
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _resolve(module: str, root: Path) -> str:
    """A dotted tvaudit module as a name inside its layer ("tvaudit.audit.kinds" -> "kinds/__init__")."""
    rel = "/".join(module.split(".")[2:])
    if rel and root.joinpath(module.split(".")[1], rel + ".py").is_file():
        return rel
    return f"{rel}/__init__" if rel else "__init__"


def _sibling_imports(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, name inside the layer) of every import of a module of `path`'s own layer; `from pkg import sub`
    names the submodule where `sub` is one."""
    layer = path.relative_to(root).parts[0]
    package = ["tvaudit", *path.relative_to(root).with_suffix("").parts][:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) + 1 - node.level] + ([node.module] if node.module else [])) \
                if node.level else node.module or ""
            targets = [f"{base}.{a.name}" for a in node.names if _is_module(f"{base}.{a.name}", root)] or [base]
        else:
            continue
        out += [(node.lineno, _resolve(t, root)) for t in targets if t.split(".")[:2] == ["tvaudit", layer]]
    return out


def _matches(name: str, patterns: tuple[str, ...]) -> bool:
    return any(fnmatchcase(name, p) for p in patterns)


def inside_violations(root: Path | None = None, rules: list[Inside] | None = None) -> list[str]:
    root = root or SRC
    found = []
    for path in sorted(root.rglob("*.py")):
        if len(path.relative_to(root).parts) < 2:
            continue  # the helpers below every layer
        layer, own = path.relative_to(root).parts[0], _name(path, root)
        for rule in rules if rules is not None else INSIDE:
            if rule.layer != layer or not _matches(own, rule.modules) or _matches(own, rule.unless):
                continue
            for line, target in _sibling_imports(path, root):
                if target != own and _matches(target, rule.refuses) and not _matches(target, rule.allows):
                    found.append(f"{layer}/{own}.py:{line} imports {layer}/{target} ({rule.name}: {rule.why})")
    return found


def test_no_module_imports_a_sibling_its_layers_rules_forbid():
    found = inside_violations()
    assert found == [], "\n".join(found)


def test_every_base_module_has_a_rule():
    bases = sorted(f"{p.relative_to(SRC).parts[0]}/{_name(p, SRC)}" for p in SRC.rglob("base.py"))
    assert bases == sorted(f"{layer}/{base}" for layer, (base, _) in BASES.items())


def _concrete(patterns: tuple[str, ...], avoid: tuple[str, ...], stem: str) -> str:
    """A module name matching one of `patterns` and none of `avoid`."""
    for p in patterns:
        for name in (p.replace("*", stem), p.replace("*", ""), p):
            if fnmatchcase(name, p) and not _matches(name, avoid):
                return name
    raise AssertionError(f"no name matches {patterns} outside {avoid}")


@pytest.mark.parametrize("rule", INSIDE, ids=lambda r: r.name)
def test_each_inside_rule_sees_a_violation(tmp_path, rule):
    """A synthetic tree with one module the rule covers importing one it refuses: the rule reports it, and
    the same module importing only what the rule allows is clean."""
    own = _concrete(rule.modules, rule.unless, "zz_plugin")
    target = _concrete(rule.refuses, (*rule.allows, own), "zz_other")
    for name in (own, target, *rule.allows):
        if "*" in name:
            continue
        f = tmp_path / rule.layer / f"{name}.py"
        f.parent.mkdir(parents=True, exist_ok=True)
        for parent in f.relative_to(tmp_path).parents[:-1]:  # every package along the way
            (tmp_path / parent / "__init__.py").touch()
        if not f.exists():
            f.write_text("")
    dotted = "tvaudit." + rule.layer + "." + target.removesuffix("/__init__").replace("/", ".")
    src = tmp_path / rule.layer / f"{own}.py"
    src.write_text(f"import os\n\n\ndef f():\n    from {dotted} import thing\n")
    where = f"{rule.layer}/{own}.py:5 imports {rule.layer}/{target} ({rule.name}: "
    assert [v for v in inside_violations(tmp_path, [rule]) if v.startswith(where)] == \
        inside_violations(tmp_path, [rule]) != []
    allowed = [a for a in rule.allows if "*" not in a and a != own]
    src.write_text("".join(f"from tvaudit.{rule.layer}.{a.removesuffix('/__init__').replace('/', '.')} import x\n"
                           for a in allowed))
    assert inside_violations(tmp_path, [rule]) == []


def test_the_diagnostics_inversion_is_seen(tmp_path):
    """The one inversion issue 28 names: the contract's base typing against the runner's DiagnoseRun."""
    (tmp_path / "diagnostics").mkdir()
    for name in ("__init__", "run", "view"):
        (tmp_path / "diagnostics" / f"{name}.py").write_text("")
    (tmp_path / "diagnostics" / "base.py").write_text(
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from tvaudit.diagnostics.run import DiagnoseRun\n")
    assert [v.split(" (")[0] for v in inside_violations(tmp_path)] == \
        ["diagnostics/base.py:4 imports diagnostics/run"]
    (tmp_path / "diagnostics" / "base.py").write_text("from tvaudit.diagnostics.view import DiagnoseRun\n")
    assert inside_violations(tmp_path) == []


def test_from_a_package_import_a_submodule_names_the_submodule(tmp_path):
    (tmp_path / "diagnostics").mkdir()
    for name in ("__init__", "energy", "base"):
        (tmp_path / "diagnostics" / f"{name}.py").write_text("")
    (tmp_path / "diagnostics" / "interference.py").write_text(
        "from tvaudit.diagnostics import base, energy\nfrom . import energy as e\nimport tvaudit.diagnostics\n")
    assert [v.split(" (")[0] for v in inside_violations(tmp_path)] == [
        "diagnostics/interference.py:1 imports diagnostics/energy",
        "diagnostics/interference.py:2 imports diagnostics/energy",
        "diagnostics/interference.py:3 imports diagnostics/__init__"]
