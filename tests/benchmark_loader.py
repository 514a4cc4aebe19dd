"""Import a script of ``benchmarks/`` (not a package) as a module, for its smoke tests."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` (``name`` with its folder, e.g. ``"learning/goto_eval"``) as a fresh
    module named after the script."""
    path = BENCHMARKS / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"no benchmark script {path} (see benchmarks/README.md)")
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_benchmark(name: str, args: list[str], folder: Path) -> dict:
    """Run ``benchmarks/<name>.py``'s ``main(args + ["--output", <a file in folder>])`` and return
    its result, after checking that the JSON it wrote is that result."""
    out = Path(folder) / f"{Path(name).name}.json"
    result = load_benchmark(name).main([*args, "--output", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    return result
