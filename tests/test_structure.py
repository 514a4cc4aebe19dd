"""The package's structure: imports run one way along the data flow, no module imports another's
private names, and the package uses only public names of transformers (so that an upgrade of it
cannot break the package through a private member)."""

import ast
import functools
import importlib
import importlib.util
import inspect
import pathlib
import textwrap

import ricol_trl

ROOT = pathlib.Path(ricol_trl.__file__).parent

#: The data flow, upstream first: a part may import only the parts before it.
ORDER = ["durability", "synced", "envs", "experts", "prompts", "scoring", "trajectories", "models", "rollout", "reflectors",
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


# ------------------------------------------------------------------ only public transformers API
#: transformers classes whose members a call with an underscore keyword is checked against, besides
#: the transformers bases of the module's own classes (a receiver's type is not known statically)
PUBLIC_API_CLASSES = ("Trainer", "TrainingArguments", "TrainerCallback", "PreTrainedModel", "PreTrainedTokenizerBase")


def _private(name: str) -> bool:
    """A single-underscore name (dunders such as ``__init__`` are the language's, not private)."""
    return name.startswith("_") and not name.startswith("__")


def _is_transformers(obj) -> bool:
    module = obj.__name__ if inspect.ismodule(obj) else getattr(obj, "__module__", None)
    return isinstance(module, str) and module.split(".")[0] == "transformers"


def _self_stores(tree: ast.AST) -> set[str]:
    """The attributes ``tree`` assigns on ``self``."""
    return {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store)
            and isinstance(node.value, ast.Name) and node.value.id == "self"}


@functools.cache
def _defined_by(cls: type) -> frozenset[str]:
    """What ``cls`` itself defines: its class dictionary and the attributes its methods assign on self."""
    names = set(vars(cls))
    try:
        names |= _self_stores(ast.parse(textwrap.dedent(inspect.getsource(cls))))
    except (OSError, TypeError, SyntaxError):
        pass
    return frozenset(names)


def _transformers_names(cls: type) -> set[str]:
    """Every name that the transformers classes of ``cls``'s MRO define."""
    return {name for klass in cls.__mro__ if _is_transformers(klass) for name in _defined_by(klass)}


def _ours(cls: type) -> set[str]:
    """Every name that the ricol_trl classes of ``cls``'s MRO define."""
    return {name for klass in cls.__mro__ if klass.__module__.split(".")[0] == "ricol_trl" for name in _defined_by(klass)}


def _walk_skipping_classes(node: ast.AST):
    """``ast.walk`` of a class's body that does not enter nested classes (checked on their own)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.ClassDef):
            continue
        yield child
        yield from _walk_skipping_classes(child)


def transformers_private_uses(source: str, module: str = "<string>", package: str | None = None) -> list[str]:
    """Where ``source`` relies on a private name of transformers ("module:line: what"):

    (a) a class deriving from a transformers class (Trainer, TrainingArguments, TrainerCallback, ...)
        defines a single-underscore member -- method, class attribute, or attribute assigned on
        ``self`` -- that the transformers base defines too (it overrides a private member);
    (b) ``self._name`` / ``cls._name`` inside such a class where ``_name`` is the transformers base's
        and not the class's own, ``super()._name``, or ``X._name`` where X is a transformers class or
        module;
    (c) a keyword starting with ``_`` in a call of a transformers method (``self.m`` / ``super().m``
        where the base defines ``m``, ``X.m`` with X from transformers, or any ``obj.m`` where ``m``
        is a method of :data:`PUBLIC_API_CLASSES` or of the module's transformers bases);
    (d) an import of an underscore name, or from an underscore module, of transformers.

    ``package`` resolves relative imports (to find a base class defined in another ricol_trl module)."""
    tree = ast.parse(source)
    found: list[str] = []
    bound: dict[str, tuple[str, str | None]] = {}   # local name -> (module, attribute or None)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                if package is None:
                    continue
                target = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
            else:
                target = node.module or ""
            if target.split(".")[0] == "transformers":
                private = [part for part in target.split(".") if _private(part)]
                private += [alias.name for alias in node.names if _private(alias.name)]
                if private:
                    found.append(f"{module}:{node.lineno}: (d) imports {', '.join(private)} from {target}")
            for alias in node.names:
                bound[alias.asname or alias.name] = (target, alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "transformers" and any(_private(p) for p in alias.name.split(".")):
                    found.append(f"{module}:{node.lineno}: (d) imports {alias.name}")
                if alias.asname:
                    bound[alias.asname] = (alias.name, None)
                else:
                    bound[alias.name.split(".")[0]] = (alias.name.split(".")[0], None)
    classes = {node.name: node for node in ast.walk(tree) if isinstance(node, ast.ClassDef)}
    resolved: dict[str, object] = {}

    def load(name: str):
        """The object an imported name is bound to (imported on first use), or None."""
        if name not in resolved:
            resolved[name] = None
            if name in bound:
                target, attribute = bound[name]
                try:
                    obj = importlib.import_module(target)
                    if attribute is not None:
                        try:
                            obj = getattr(obj, attribute)
                        except AttributeError:
                            obj = importlib.import_module(f"{target}.{attribute}")
                    resolved[name] = obj
                except (ImportError, AttributeError):
                    pass
        return resolved[name]

    def value_of(expr: ast.AST):
        """A base or receiver expression as an object (an import) or a ClassDef (this source), or None."""
        if isinstance(expr, ast.Name):
            return classes[expr.id] if expr.id in classes and expr.id not in bound else load(expr.id)
        if isinstance(expr, ast.Attribute):
            owner = value_of(expr.value)
            return getattr(owner, expr.attr, None) if owner is not None and not isinstance(owner, ast.ClassDef) else None
        return None

    def names_of(node: ast.ClassDef, seen=()) -> tuple[set[str], set[str]]:
        """(names its transformers bases define, names it and its ricol_trl bases define)."""
        theirs = set()
        ours = {item.name for item in node.body if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef))}
        for item in node.body:
            targets = item.targets if isinstance(item, ast.Assign) else [item.target] if isinstance(item, ast.AnnAssign) else []
            ours |= {target.id for target in targets if isinstance(target, ast.Name)}
        ours |= _self_stores(node)
        for base in node.bases:
            value = value_of(base)
            if isinstance(value, ast.ClassDef) and value.name not in seen:
                more_theirs, more_ours = names_of(value, seen + (node.name,))
                theirs, ours = theirs | more_theirs, ours | more_ours
            elif isinstance(value, type):
                theirs |= _transformers_names(value)
                ours |= _ours(value)
        return theirs, ours

    def is_super(expr: ast.AST) -> bool:
        return isinstance(expr, ast.Call) and isinstance(expr.func, ast.Name) and expr.func.id == "super"

    def private_keywords(call: ast.Call) -> list[str]:
        return [keyword.arg for keyword in call.keywords if keyword.arg and _private(keyword.arg)]

    api = set()
    for name in PUBLIC_API_CLASSES:
        api |= _transformers_names(getattr(importlib.import_module("transformers"), name))
    checked: set[int] = set()   # nodes already reported from inside a class
    for node in classes.values():
        theirs, ours = names_of(node)
        if not theirs:
            continue   # not a transformers subclass
        api |= theirs
        private_theirs = {name for name in theirs if _private(name)}
        own = {item.name: item.lineno for item in node.body if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef))}
        for item in node.body:
            targets = item.targets if isinstance(item, ast.Assign) else [item.target] if isinstance(item, ast.AnnAssign) else []
            own.update({target.id: item.lineno for target in targets if isinstance(target, ast.Name)})
        for sub in _walk_skipping_classes(node):
            if isinstance(sub, ast.Attribute) and isinstance(sub.ctx, ast.Store) and isinstance(sub.value, ast.Name) \
                    and sub.value.id == "self":
                own.setdefault(sub.attr, sub.lineno)
        for name, line in sorted(own.items(), key=lambda item: item[1]):
            if name in private_theirs:
                found.append(f"{module}:{line}: (a) {node.name}.{name} overrides transformers' private {name}")
        for sub in _walk_skipping_classes(node):
            if isinstance(sub, ast.Attribute) and _private(sub.attr) and not isinstance(sub.ctx, ast.Store):
                receiver = sub.value
                if is_super(receiver) and sub.attr in private_theirs:
                    found.append(f"{module}:{sub.lineno}: (b) super().{sub.attr} is transformers' private {sub.attr}")
                    checked.add(id(sub))
                elif isinstance(receiver, ast.Name) and receiver.id in ("self", "cls") and sub.attr in private_theirs \
                        and sub.attr not in ours:
                    found.append(f"{module}:{sub.lineno}: (b) {receiver.id}.{sub.attr} is transformers' private {sub.attr}")
                    checked.add(id(sub))
            if isinstance(sub, ast.Call) and isinstance(sub.func, ast.Attribute) and private_keywords(sub):
                receiver, method = sub.func.value, sub.func.attr
                if (is_super(receiver) and method in theirs) or (
                        isinstance(receiver, ast.Name) and receiver.id in ("self", "cls") and method in theirs
                        and method not in ours):
                    found.append(f"{module}:{sub.lineno}: (c) {method}({', '.join(k + '=' for k in private_keywords(sub))}) "
                                 "passes a private keyword of transformers")
                    checked.add(id(sub))
    for sub in ast.walk(tree):
        if id(sub) in checked:
            continue
        if isinstance(sub, ast.Attribute) and _private(sub.attr) and not is_super(sub.value):
            owner = value_of(sub.value)
            if owner is not None and not isinstance(owner, ast.ClassDef) and _is_transformers(owner):
                found.append(f"{module}:{sub.lineno}: (b) {ast.unparse(sub)} is a private name of transformers")
        if isinstance(sub, ast.Call) and private_keywords(sub):
            method = sub.func.attr if isinstance(sub.func, ast.Attribute) else getattr(sub.func, "id", None)
            owner = value_of(sub.func)
            if method in api or (owner is not None and not isinstance(owner, ast.ClassDef) and _is_transformers(owner)):
                found.append(f"{module}:{sub.lineno}: (c) {method}({', '.join(k + '=' for k in private_keywords(sub))}) "
                             "passes a private keyword of transformers")
    return sorted(set(found), key=lambda text: int(text.split(":")[1]))


def _package_modules():
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        yield path, module, package


def test_the_package_uses_only_public_transformers_names():
    found = [use for path, module, package in _package_modules()
             for use in transformers_private_uses(path.read_text(), module, package)]
    assert not found, "\n".join(found)


#: the private uses the package had before it moved to public hooks (issue 24), beside private
#: helpers of its own that are fine
FORMER_PRIVATE_USES = '''
from functools import cached_property
from transformers import Trainer, TrainerCallback, TrainingArguments
from transformers.trainer import _is_peft_model
from transformers.utils import _private_module


class Config(TrainingArguments):
    _ours: int = 0

    @cached_property
    def _setup_devices(self):
        return TrainingArguments._setup_devices.func(self)

    def _check(self):
        return self._ours


class Seal(TrainerCallback):
    def __init__(self, trainer):
        self.trainer = trainer

    def on_save(self, args, state, control, **kwargs):
        self.trainer._seal(state.global_step)


class MyTrainer(Trainer):
    def push_to_hub(self, **kwargs):
        self.save_model(_internal_call=True)
        self._finish_current_push()
        self._seal(0)
        self._buffer = []

    def _save_checkpoint(self, model, trial):
        run_dir = self._get_output_dir(trial=trial)
        super()._save_checkpoint(model, trial)

    def _seal(self, step):
        return self._buffer


def helper(trainer):
    trainer.save_model("out", _internal_call=True)
    return _private(1)


def _private(value):
    return value
'''


def test_the_public_api_check_catches_each_former_private_use():
    found = transformers_private_uses(FORMER_PRIVATE_USES)
    lines = FORMER_PRIVATE_USES.splitlines()

    def line_of(text: str) -> int:
        return next(n for n, line in enumerate(lines, 1) if text in line)

    expected = [
        (line_of("import _is_peft_model"), "(d) imports _is_peft_model"),
        (line_of("import _private_module"), "(d) imports _private_module"),
        (line_of("def _setup_devices"), "(a) Config._setup_devices overrides"),
        (line_of("TrainingArguments._setup_devices.func"), "(b) TrainingArguments._setup_devices"),
        (line_of("self.save_model(_internal_call=True)"), "(c) save_model(_internal_call=)"),
        (line_of("self._finish_current_push()"), "(b) self._finish_current_push"),
        (line_of("def _save_checkpoint"), "(a) MyTrainer._save_checkpoint overrides"),
        (line_of("self._get_output_dir"), "(b) self._get_output_dir"),
        (line_of("super()._save_checkpoint"), "(b) super()._save_checkpoint"),
        (line_of('trainer.save_model("out", _internal_call=True)'), "(c) save_model(_internal_call=)"),
    ]
    # each former use, in line order, and nothing else (the module's own private names pass)
    assert len(found) == len(expected), "\n".join(found)
    for (line, what), text in zip(expected, found):
        assert text.startswith(f"<string>:{line}: {what}"), (text, line, what)


# ------------------------------------------------------------------ sizes a reader can hold
def _definitions():
    for path in sorted(ROOT.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                yield path.relative_to(ROOT.parent), node


def test_no_function_in_the_package_is_over_100_lines():
    long = [f"{path}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for path, node in _definitions()
            if not isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > 100]
    assert not long, long


def test_the_trainer_class_stays_a_trainer():
    (trainer,) = [node for path, node in _definitions() if isinstance(node, ast.ClassDef) and node.name == "RICOLTrainer"]
    assert trainer.end_lineno - trainer.lineno + 1 <= 450
