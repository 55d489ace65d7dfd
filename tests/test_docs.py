"""The docs against the tree and the code; these need no server.

- The README stays short, its links resolve and its map reaches every guide in ``docs/``.
- The architecture page's module table (between ``<!-- layout:begin -->`` and
  ``<!-- layout:end -->`` in ``docs/architecture.md``) lists what exists and every part there
  is: every Python subpackage and top-level module of ``client-py/hcg`` (dunder modules aside),
  and every Rust module file and module folder under ``server/*/src``.
- Its Python layers (``<!-- layers:begin -->`` ... ``<!-- layers:end -->``) name every unit of
  ``hcg`` once, no module imports a later layer (an AST scan, function bodies included), and the
  first layer, the env client, imports neither torch nor ray.
- The evaluation page's mode table (``<!-- modes:begin -->`` ... ``<!-- modes:end -->`` in
  ``docs/evaluation.md``) is ``hcg.agent.modes.MODES``, mode by mode and column by column.
- The seeding page's seed map (``<!-- seeds:begin -->`` ... ``<!-- seeds:end -->``) states
  every constant of ``hcg.seeds`` with its value.

Links inside ``docs/`` are checked by the strict mkdocs build (``scripts/test.sh``).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_PAGE = ROOT / "docs" / "architecture.md"
README_MAX_LINES = 200
# A markdown link's target: [text](target), images included; not inside code spans.
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def layout_paths() -> list[str]:
    """The paths of the architecture page's layout table, in order."""
    text = LAYOUT_PAGE.read_text()
    begin, end = "<!-- layout:begin -->", "<!-- layout:end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, (
        f"{LAYOUT_PAGE}: one table between {begin} and {end}"
    )
    table = text.split(begin, 1)[1].split(end, 1)[0]
    paths = []
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2 or not cells[0].startswith("`"):
            continue  # the header, its rule, blank lines
        match = re.fullmatch(r"`([^`]+)`", cells[0])
        assert match, f"{LAYOUT_PAGE}: the path cell must be one code span: {line!r}"
        paths.append(match.group(1))
    assert paths, f"{LAYOUT_PAGE}: the layout table is empty"
    return paths


def normalise(path: str) -> str:
    return path.rstrip("/")


def expected_python() -> set[str]:
    """client-py/hcg's subpackages and top-level modules, as repository paths."""
    package = ROOT / "client-py" / "hcg"
    parts = set()
    for entry in package.iterdir():
        if entry.is_dir() and (entry / "__init__.py").exists():
            parts.add(entry.relative_to(ROOT).as_posix())
        elif entry.suffix == ".py" and not entry.name.startswith("__"):
            parts.add(entry.relative_to(ROOT).as_posix())
    return parts


def expected_rust() -> set[str]:
    """Every .rs file and every folder holding one under server/*/src, as repository paths."""
    parts = set()
    for src in sorted((ROOT / "server").glob("*/src")):
        for path in src.rglob("*.rs"):
            parts.add(path.relative_to(ROOT).as_posix())
            folder = path.parent
            while folder != src:
                parts.add(folder.relative_to(ROOT).as_posix())
                folder = folder.parent
    return parts


def test_layout_table_paths_exist():
    missing = [p for p in layout_paths() if not (ROOT / p).exists()]
    assert not missing, f"docs/architecture.md lists paths that do not exist: {missing}"


def test_layout_table_lists_every_module():
    listed = {normalise(p) for p in layout_paths()}
    python, rust = expected_python(), expected_rust()
    assert python and rust, "found no Python package or Rust crate to check against"
    unlisted = sorted((python | rust) - listed)
    assert not unlisted, f"docs/architecture.md's layout table does not list: {unlisted}"


def test_layout_table_has_no_duplicates():
    paths = [normalise(p) for p in layout_paths()]
    duplicates = sorted({p for p in paths if paths.count(p) > 1})
    assert not duplicates, f"docs/architecture.md lists twice: {duplicates}"


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"
    )


def relative_links(path: Path) -> list[str]:
    text = path.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # fenced code
    text = re.sub(r"`[^`\n]*`", "", text)  # code spans
    targets = [m.group(1) for m in LINK.finditer(text)]
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:", t) and not t.startswith("#")]


def test_readme_and_changelog_links_resolve():
    checked = 0
    for doc in (ROOT / "README.md", ROOT / "CHANGELOG.md"):
        for target in relative_links(doc):
            file_part = target.split("#", 1)[0]
            assert (doc.parent / file_part).exists(), (
                f"{doc.name} links to {target}, which does not exist"
            )
            checked += 1
    assert checked >= 10, f"only {checked} relative links found in README.md and CHANGELOG.md"


def test_readme_links_reach_every_docs_guide():
    linked = {t.split("#", 1)[0] for t in relative_links(ROOT / "README.md")}
    guides = {
        p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md") if p.name != "index.md"
    }
    unlinked = sorted(guides - linked)
    assert not unlinked, f"README.md's map of the docs leaves out: {unlinked}"


# -- the Python layers -------------------------------------------------------------------------

PACKAGE = ROOT / "client-py" / "hcg"
EXTRAS_NOT_IN_FIRST_LAYER = ("torch", "ray")


def layers() -> list[list[str]]:
    """The architecture page's Python layers, in order: each bullet between
    ``<!-- layers:begin -->`` and ``<!-- layers:end -->`` names its units as code spans before
    its first colon."""
    text = LAYOUT_PAGE.read_text()
    begin, end = "<!-- layers:begin -->", "<!-- layers:end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, (
        f"{LAYOUT_PAGE}: one list of layers between {begin} and {end}"
    )
    block = text.split(begin, 1)[1].split(end, 1)[0]
    bullets = re.split(r"\n\s*- ", "\n" + block.strip())
    out = []
    for bullet in (b for b in bullets if b.strip()):
        head = bullet.split(": ", 1)[0]
        names = re.findall(r"`(hcg(?:\.[a-z_0-9]+)?)`", head)
        assert names, f"{LAYOUT_PAGE}: a layer that names no unit: {bullet[:60]!r}"
        out.append(names)
    return out


def unit_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def module_imports(path: Path) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in ``path``, function bodies included."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("").parts
    package = list(rel if path.name == "__init__.py" else rel[:-1])
    if path.name == "__init__.py":
        package = package[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((name, node.lineno))
    return out


def units_and_imports() -> dict[str, list[tuple[str, str, int]]]:
    """Unit -> (imported module, file, line) for every module of ``client-py/hcg`` but the
    generated ``hcg/v1``."""
    out: dict[str, list[tuple[str, str, int]]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] == "v1" or path.name == "__main__.py":
            continue
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        where = path.relative_to(ROOT).as_posix()
        imports = [(name, where, line) for name, line in module_imports(path)]
        out.setdefault(unit_of(".".join(parts)), []).extend(imports)
    return out


def test_layers_name_every_unit_once():
    listed = [u for layer in layers() for u in layer]
    duplicates = sorted({u for u in listed if listed.count(u) > 1})
    assert not duplicates, f"docs/architecture.md's layers name twice: {duplicates}"
    units = set(units_and_imports()) - {"hcg.v1"}
    assert set(listed) == units, (
        f"docs/architecture.md's layers leave out {sorted(units - set(listed))} and name "
        f"{sorted(set(listed) - units)}, which is no part of hcg"
    )


def test_no_layer_imports_a_later_one():
    rank = {u: i for i, layer in enumerate(layers()) for u in layer}
    upward = []
    for unit, imports in sorted(units_and_imports().items()):
        for name, where, line in imports:
            target = unit_of(name)
            if target in rank and target != "hcg.v1" and rank[target] > rank[unit]:
                upward.append(f"{where}:{line} ({unit}) imports {name}")
    assert not upward, "imports against docs/architecture.md's layers:\n" + "\n".join(upward)


def test_first_layer_needs_no_torch_nor_ray():
    first = set(layers()[0])
    found = [
        f"{where}:{line} imports {name}"
        for unit, imports in units_and_imports().items()
        if unit in first
        for name, where, line in imports
        if name.split(".")[0] in EXTRAS_NOT_IN_FIRST_LAYER
    ]
    assert not found, "the env client's layer imports an extra it must not:\n" + "\n".join(found)


# -- the agent's modes -------------------------------------------------------------------------

EVALUATION_PAGE = ROOT / "docs" / "evaluation.md"


def mode_table() -> dict[str, list[str]]:
    """docs/evaluation.md's mode table (between ``<!-- modes:begin -->`` and
    ``<!-- modes:end -->``): mode name -> its cells after the name, code spans unwrapped."""
    text = EVALUATION_PAGE.read_text()
    begin, end = "<!-- modes:begin -->", "<!-- modes:end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, (
        f"{EVALUATION_PAGE}: one mode table between {begin} and {end}"
    )
    rows = {}
    for line in text.split(begin, 1)[1].split(end, 1)[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2 or not cells[0].startswith("`"):
            continue  # the header, its rule
        rows[cells[0].strip("`")] = [c.replace("`", "") for c in cells[1:]]
    return rows


def test_every_agent_mode_is_in_the_evaluation_page():
    from hcg.agent.modes import MODES

    text = EVALUATION_PAGE.read_text()
    unnamed = sorted(name for name in MODES if f"`{name}`" not in text)
    assert not unnamed, f"docs/evaluation.md never names the agent modes {unnamed}"
    table = mode_table()
    assert list(table) == list(MODES), (
        f"docs/evaluation.md's mode table lists {list(table)}; hcg.agent.modes.MODES holds "
        f"{list(MODES)} (in that order)"
    )
    for name, m in MODES.items():
        expected = [
            m.label,
            m.latent,
            m.replan,
            "yes" if m.option else "no",
            m.actor,
            m.networks,
            ", ".join(m.needs) or "-",
            "yes" if m.plans else "no",
        ]
        assert table[name] == expected, (
            f"docs/evaluation.md's row of mode {name!r} says {table[name]}; the code's is "
            f"{expected}"
        )


# -- the seed map ------------------------------------------------------------------------------

SEEDING_PAGE = ROOT / "docs" / "seeding.md"


def test_seed_map_page_matches_hcg_seeds():
    from hcg import seeds

    text = SEEDING_PAGE.read_text()
    begin, end = "<!-- seeds:begin -->", "<!-- seeds:end -->"
    assert text.count(begin) == 1 and text.count(end) == 1, (
        f"{SEEDING_PAGE}: one seed table between {begin} and {end}"
    )
    table = text.split(begin, 1)[1].split(end, 1)[0]
    constants = {
        name: value
        for name, value in vars(seeds).items()
        if name.isupper() and isinstance(value, int | dict)
    }
    assert constants, "found no constant in hcg/seeds.py"
    wrong = []
    for name, value in constants.items():
        if isinstance(value, dict):
            if name == "DATA_FIRST":
                continue  # CLUTTER_DATA and SINGLE_DATA again, by kind
            if f"`{name}`" not in table:
                wrong.append(f"{name} is not named")
            for key, v in value.items():
                if not re.search(rf"\b{key} {v:,}(?!\d|,\d)", table):
                    wrong.append(f"{name}[{key!r}] = {v:,} is not in the table as '{key} {v:,}'")
        elif not re.search(rf"`{name}` = {value:,}(?!\d|,\d)", table):
            wrong.append(f"{name} = {value:,} is not in the table as '`{name}` = {value:,}'")
    assert not wrong, "docs/seeding.md's seed map against hcg/seeds.py:\n" + "\n".join(wrong)
