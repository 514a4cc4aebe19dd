"""The package's structure: imports run one way along the data flow, and no module imports another's
private names."""

import ast
import pathlib

import ricol_trl

ROOT = pathlib.Path(ricol_trl.__file__).parent

#: The data flow, upstream first: a part may import only the parts before it.
ORDER = ["durability", "envs", "experts", "prompts", "scoring", "trajectories", "models", "rollout", "reflectors",
         "advantages", "targets", "ricl", "iteration", "losses", "trainer", "grpo", "viewer", "cli"]


def _imports():
    """(importing module, imported module, names) for every import of a ricol_trl module."""
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.startswith("ricol_trl"):
                    yield module, target, [alias.name for alias in node.names]
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("ricol_trl"):
                        yield module, alias.name, []


def _part(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_part_is_placed_in_the_data_flow():
    parts = {_part(m) for m, _, _ in _imports()} | {_part(t) for _, t, _ in _imports()}
    assert parts - {None} <= set(ORDER), f"place {sorted(parts - {None} - set(ORDER))} in ORDER"


def test_imports_run_one_way():
    backwards = []
    for module, target, _ in _imports():
        src, dst = _part(module), _part(target)
        if src is None or dst is None or src == dst:
            continue
        if ORDER.index(dst) > ORDER.index(src):
            backwards.append(f"{module} imports {target}")
    assert not backwards, backwards


def test_no_private_name_is_imported_across_modules():
    private = [f"{module} imports {name} from {target}" for module, target, names in _imports()
               for name in names if name.startswith("_") and target != module]
    assert not private, private
