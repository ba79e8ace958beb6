"""The dependency rule of docs/architecture.md ("Package layout and the dependency rule"), checked on the source.

Every module of fvla_rl is parsed (not imported). Every ``import`` / ``from ... import`` of an fvla_rl module, at
module level or inside a function or class, is an edge from the importing module's *part* (its subpackage or
top-level module) to the imported one's; an edge is allowed within a part and down the layer table that the page
states, which this test reads from it (so the rule is written once). Imports under ``if TYPE_CHECKING:`` never run
and are not counted. A broken rule fails naming ``file:line``, the edge and the imported module.
"""

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "fvla_rl"
DOC = ROOT / "docs" / "architecture.md"
SECTION = "## Package layout and the dependency rule"
# the doc's other sentence the parse can check: a model file never imports Ray, Hydra or wandb
NEVER = {"models": ("ray", "hydra", "omegaconf", "wandb")}


def read_layers(doc: str) -> list[tuple[str, ...]]:
    """The layer table of the section: ``| <n> | `part` `part` | ... |`` rows, in order, as tuples of part names."""
    section = doc.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| (\d+) \| ((?:`[\w.]+` ?)+)\|", section, flags=re.M)
    assert rows, f"no layer table (| 0 | `keys` ... |) under {SECTION!r} in {DOC}"
    assert [int(n) for n, _ in rows] == list(range(len(rows))), "the layers must be numbered 0, 1, 2, ... in order"
    return [tuple(re.findall(r"`([\w.]+)`", parts)) for _, parts in rows]


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    source: str  # the importing part
    target: str  # the imported part
    module: str  # the imported module

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.source} -> {self.target} ({self.module})"


def part_of(module: str) -> str:
    """``fvla_rl.models.heads`` -> ``models``; ``fvla_rl.keys`` -> ``keys``; the root ``fvla_rl`` -> ``fvla_rl``."""
    names = module.split(".")
    return names[1] if len(names) > 1 else names[0]


def module_name(path: Path) -> str:
    names = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(names[:-1] if names[-1] == "__init__" else names)


def _is_module(name: str) -> bool:
    base = ROOT.joinpath(*name.split("."))
    return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the nodes inside ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) blocks."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skip


def imports_of(module: str, source: str, is_package: bool = False):
    """``(line, imported fvla_rl module)`` of every import in ``source`` (``module``'s text), at any depth.

    ``from fvla_rl.x import y`` imports ``fvla_rl.x.y`` when that is a module, else ``fvla_rl.x``; relative imports
    are resolved against ``module``."""
    tree = ast.parse(source)
    skip = _type_checking_only(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            yield from ((node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "fvla_rl")
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = module.split(".") if is_package else module.split(".")[:-1]
                here = here[: len(here) - node.level + 1]
                base = ".".join(here + ([node.module] if node.module else []))
            if base.split(".")[0] != "fvla_rl":
                continue
            subs = [f"{base}.{a.name}" for a in node.names if _is_module(f"{base}.{a.name}")]
            for name in subs if len(subs) == len(node.names) else [base, *subs]:
                yield node.lineno, name


def violations(
    module: str, source: str, path: str, layers: list[tuple[str, ...]], is_package: bool = False
) -> list[Violation]:
    """The imports of ``module`` that break the rule: to a higher layer, to another part of its own layer, from or
    to a part the table does not place (a new part must be placed first), and what :data:`NEVER` forbids."""
    layer = {p: i for i, parts in enumerate(layers) for p in parts}
    src = part_of(module)
    found = []
    for line, target in imports_of(module, source, is_package):
        dst = part_of(target)
        if dst == src or dst == "fvla_rl":  # its own part; the package root (``__version__``)
            continue
        if src not in layer or dst not in layer or layer[dst] >= layer[src]:
            found.append(Violation(path, line, src, dst, target))
    for node in ast.walk(ast.parse(source)):
        names = (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else [node.module or ""]
            if isinstance(node, ast.ImportFrom) and not node.level
            else []
        )
        for name in names:
            if name.split(".")[0] in NEVER.get(src, ()):
                found.append(Violation(path, node.lineno, src, name.split(".")[0], name))
    return found


@pytest.fixture(scope="module")
def layers():
    return read_layers(DOC.read_text())


def test_every_import_in_fvla_rl_follows_the_layers_of_the_architecture_page(layers):
    broken = []
    for path in sorted(PACKAGE.rglob("*.py")):
        broken += violations(
            module_name(path),
            path.read_text(),
            str(path.relative_to(ROOT)),
            layers,
            is_package=path.name == "__init__.py",
        )
    assert not broken, (
        f"{len(broken)} import(s) break the dependency rule of {DOC.relative_to(ROOT)} (a part may "
        "import its own part and lower layers only):\n" + "\n".join(map(str, broken))
    )


def test_the_table_places_every_part_of_the_package_once(layers):
    parts = [p for ps in layers for p in ps]
    assert len(parts) == len(set(parts)), parts
    have = {p.stem for p in PACKAGE.glob("*.py") if p.name != "__init__.py"} | {
        p.parent.name for p in PACKAGE.glob("*/__init__.py")
    }
    assert have - set(parts) == set(), f"parts of fvla_rl that {DOC.name} does not place in a layer"
    assert set(parts) - have == set(), f"layers of {DOC.name} that name no part of fvla_rl"


LAYERS = [("keys", "atomic"), ("envs", "data", "models"), ("runs", "collectors"), ("stages",)]


def test_the_check_names_file_line_and_edge_of_a_forbidden_import_at_module_level_and_inside_a_function():
    source = (
        "from fvla_rl import keys\n"  # a lower layer: allowed
        "from fvla_rl.runs.train import fit\n"  # its own part: allowed
        "from fvla_rl.stages.pretrain import pretrain\n"  # a higher layer
        "\n"
        "def f():\n"
        "    from fvla_rl.collectors import pool\n"  # its own layer, another part: inside a function too
        "    import fvla_rl.data.store\n"
    )  # a lower layer: allowed
    found = violations("fvla_rl.runs.fake", source, "fvla_rl/runs/fake.py", LAYERS)
    assert [str(v) for v in found] == [
        "fvla_rl/runs/fake.py:3: runs -> stages (fvla_rl.stages.pretrain)",
        "fvla_rl/runs/fake.py:6: runs -> collectors (fvla_rl.collectors.pool)",
    ]


def test_the_check_resolves_relative_imports_skips_type_checking_blocks_and_refuses_unplaced_parts():
    source = (
        "from typing import TYPE_CHECKING\n"
        "from ..envs import maniskill\n"  # data -> envs, written relatively
        "if TYPE_CHECKING:\n"
        "    from fvla_rl.models.heads import ActionHead\n"
    )  # an annotation only: not counted
    assert [str(v) for v in violations("fvla_rl.data.fake", source, "d.py", LAYERS)] == [
        "d.py:2: data -> envs (fvla_rl.envs.maniskill)"
    ]
    assert [v.target for v in violations("fvla_rl.newpart", "import fvla_rl.keys\n", "n.py", LAYERS)] == ["keys"]
    assert [v.target for v in violations("fvla_rl.models.fake", "import ray\n", "m.py", LAYERS)] == ["ray"]


def test_the_layer_table_is_read_from_the_page():
    doc = (
        f"{SECTION}\n\n| layer | parts | what |\n| --- | --- | --- |\n"
        "| 0 | `keys` `atomic` | leaves |\n| 1 | `data` | nouns |\n\n## Next"
    )
    assert read_layers(doc) == [("keys", "atomic"), ("data",)]


HEAVY = ("torch", "ray", "mani_skill", "sapien", "transformers", "diffusers", "wandb", "hydra", "omegaconf", "cv2")


@pytest.mark.parametrize("module", ["fvla_rl", "fvla_rl.cli"])
def test_importing_the_package_and_its_cli_loads_no_heavy_library(module):
    """The page's "importing fvla_rl is cheap": `fvla --help` and `import fvla_rl` load none of these (a fresh process,
    since this one has them all)."""
    import subprocess
    import sys

    code = f"import sys, {module}; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout.split()
    assert out == [], f"import {module} loads {out}: import them inside the function that needs them"
