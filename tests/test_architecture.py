"""The layering docs/architecture.md promises, as allow-lists: what each part of the tree may import.

Read two ways: every import statement of a part's files (``imports``), and what importing the part
actually loads (a fresh interpreter's ``sys.modules``), which also catches an import made through another
module.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The layer both processes share: the protocol, its codes and profiles, the transport, time, the file checks
# and the shared options. firmware_sim may import nothing else of hilservo, and it imports nothing above it.
SHARED = "hilservo.shared"
# The root (its version), the DBC/EDS files (data) and the shared layer's package files (a docstring each)
PACKAGES = ("hilservo", "hilservo.dbc", "hilservo.shared", "hilservo.shared.cia402")
# The floors, lowest first: a module imports only from its own floor or lower ones (the root package,
# hilservo/__init__.py, is below all). firmware_sim is the machine, beside the pure laws.
FLOORS = (
    ("hilservo.shared",),
    ("hilservo.controllers", "hilservo.motion", "firmware_sim"),
    ("hilservo.bus", "hilservo.rt"),
    ("hilservo.loop", "hilservo.cia402"),
    ("hilservo.analysis",),
    ("hilservo.rig",),
    ("hilservo.ident", "hilservo.paper", "hilservo.sweep", "hilservo.console"),
    ("hilservo.verify",),
    ("hilservo.cli", "hilservo.__main__"),
)
TRANSPORT = ("can", "canopen", "cantools")

# Each part of hilservo and what of hilservo (and of the bus libraries) it may import.
PURE = {
    # step objects: numbers in, numbers out; no bus, no loop, no runs
    "hilservo/controllers": ("hilservo.controllers", "hilservo.shared.commands"),
    "hilservo/motion": ("hilservo.motion", "hilservo.shared.schema", "hilservo.shared.pacing",
                        "hilservo.controllers.base"),  # the paper's J_id, B_id: can the amplifiers follow a path?
    "hilservo/analysis/indexes.py": (),
    # identification: the excitation law, the model and the estimators (the runs are in ident/session.py)
    "hilservo/ident/program.py": ("hilservo.motion", "hilservo.controllers.base", "hilservo.shared.pacing"),
    "hilservo/ident/model.py": (),
    "hilservo/ident/estimate.py": ("hilservo.ident.model", "hilservo.ident.program"),
    "firmware_sim/plant.py": (),
    "firmware_sim/fmu.py": ("hilservo.shared.schema",  # a user's machine: FMPy, no bus
                            "hilservo.shared.process_exit"),  # a PythonFMU's exit code must not run
    "firmware_sim/drive.py": ("firmware_sim.plant", "firmware_sim.fmu", "firmware_sim.scenario",
                              "hilservo.shared.codes"),
}


def module_of(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    base = ROOT / name.replace(".", "/")
    return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def _runtime_nodes(tree: ast.AST):
    """Every node but those under ``if TYPE_CHECKING:`` (annotations only, never imported at run time)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
            stack.extend(node.orelse)
            continue
        yield node
        stack.extend(ast.iter_child_nodes(node))


def imports(path: Path) -> set[str]:
    """Every module a file imports at run time, at any depth (a function's lazy import too): ``from a import b``
    names ``a.b`` where that is a module of ours, else ``a``."""
    names = set()
    for node in _runtime_nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                names.add(sub if ours(sub) and is_module(sub) else node.module)
    return names


def files(part: str) -> list[Path]:
    p = ROOT / part
    return sorted(p.rglob("*.py")) if p.is_dir() else [p]


def ours(name: str) -> bool:
    return name.split(".")[0] in ("hilservo", "firmware_sim")


def within(name: str, parts) -> bool:
    return any(name == a or name.startswith(a + ".") for a in parts)


def allowed(name: str, allow: tuple) -> bool:
    return name in PACKAGES or within(name, allow)


def floor(name: str) -> int:
    """The floor of a module of ours (-1: the root package, below all)."""
    if name in PACKAGES:
        return -1
    found = [i for i, parts in enumerate(FLOORS) if within(name, parts)]
    assert found, f"{name} stands on no floor: add its package to FLOORS"
    return found[0]


def graph() -> dict[str, set[str]]:
    """Every module of ours and the modules of ours it imports at run time."""
    found = {}
    for path in files("hilservo") + files("firmware_sim"):
        found[module_of(path)] = {n for n in imports(path) if ours(n)}
    return found


@pytest.mark.parametrize("part", sorted(PURE))
def test_step_objects_import_only_their_own_part(part):
    for path in files(part):
        for name in imports(path):
            assert name.split(".")[0] not in TRANSPORT, f"{path.relative_to(ROOT)} imports {name}"
            if ours(name):
                assert allowed(name, PURE[part]), f"{path.relative_to(ROOT)} imports {name}"


def test_firmware_sim_imports_only_the_shared_layer():
    for path in files("firmware_sim"):
        for name in imports(path):
            assert not name.startswith("hilservo") or allowed(name, (SHARED,)), f"{path.relative_to(ROOT)}: {name}"


def test_no_import_runs_from_a_lower_floor_to_a_higher_one():
    """bus and rt import nothing of loop, analysis, rig or cli; analysis nothing of rig; the shared layer
    nothing of hilservo outside itself. Every module of ours stands on a floor."""
    upward = [f"{m} (floor {floor(m)}) imports {n} (floor {floor(n)})"
              for m, names in graph().items() for n in sorted(names) if floor(n) > floor(m)]
    assert upward == []


def test_no_circles():
    """No module reaches itself through the imports of others, at run time."""
    g = graph()
    circles, state = [], {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = "open"
        for n in sorted(g.get(m, ())):
            if state.get(n) == "open":
                circles.append(" -> ".join(path[path.index(n):] + [n]))
            elif n not in state and n in g:
                visit(n, path + [n])
        state[m] = "done"

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert circles == []


def test_the_floors_are_what_the_test_says_they_are():
    """The rules can fail: an import from bus into analysis is upward, and a circle is found."""
    assert floor("hilservo.analysis.summary") > floor("hilservo.bus.recorder")
    assert floor("hilservo.rig.runs") > floor("hilservo.analysis.summary")
    assert floor("hilservo.shared.protocol") == 0 and floor("hilservo") == -1


def _loaded(*modules: str) -> list[str]:
    code = ("import importlib, json, sys\n"
            f"for m in {list(modules)!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(out.stdout)


def test_the_running_emulator_loads_nothing_of_the_controller():
    """Importing firmware-sim's whole process (both profiles' nodes) loads only the shared layer of hilservo."""
    loaded = _loaded("firmware_sim.cli", "firmware_sim.node", "firmware_sim.cia402_node", "firmware_sim.clocks")
    outside = [m for m in loaded if m.startswith("hilservo") and not allowed(m, (SHARED,))]
    assert outside == []


def test_the_laws_load_no_bus():
    loaded = _loaded("hilservo.controllers.pd", "hilservo.controllers.dob", "hilservo.controllers.arc",
                     "hilservo.controllers.plugins", "hilservo.motion")
    assert [m for m in loaded if m.split(".")[0] in TRANSPORT] == []
    assert [m for m in loaded if ours(m) and not allowed(m, ("hilservo.controllers", "hilservo.motion",
                                                             "hilservo.shared.schema", "hilservo.shared.pacing",
                                                             "hilservo.shared.commands"))] == []


def test_every_module_is_in_the_architecture_page():
    """docs/architecture.md's folder table names every module of hilservo and firmware_sim."""
    page = (ROOT / "docs" / "architecture.md").read_text()
    table = "\n".join(line for line in page.splitlines() if line.startswith("| `"))
    missing = []
    for path in files("hilservo") + files("firmware_sim"):
        if path.name in ("__init__.py", "__main__.py"):
            continue
        if f"`{path.stem}`" not in table:
            missing.append(str(path.relative_to(ROOT)))
    assert missing == []


def test_the_console_is_not_in_the_cycle():
    """The console reads the run's file and hears the bus: it loads no law, no cycle loop, no run, and no
    link until a person e-stops or resets (``Profile.state_command``, as ``hilservo estop`` does)."""
    forbidden = ("hilservo.controllers", "hilservo.loop.cycle", "hilservo.loop.link", "hilservo.loop.dbc_link",
                 "hilservo.cia402.link", "hilservo.rig", "hilservo.ident")
    for path in files("hilservo/console"):
        for name in imports(path):
            assert not within(name, forbidden), \
                f"{path.relative_to(ROOT)} imports {name}"
    loaded = _loaded("hilservo.console.server", "hilservo.cli.console")
    assert [m for m in loaded if within(m, forbidden)] == []


def test_the_row_builder_is_the_columns():
    """``cycle_row``'s arguments are ``COLUMNS``, by name and in order: the loop's row cannot drift from the
    file's header."""
    import inspect

    from hilservo.loop.signal_log import COLUMNS, cycle_row, missed_row

    assert tuple(inspect.signature(cycle_row).parameters) == COLUMNS
    row = missed_row(7, 0.0028, 1.0, 2.0, 3.0, 4.0, 5.5)
    assert len(row) == len(COLUMNS) and row[COLUMNS.index("cycle")] == 7
    assert row[COLUMNS.index("period_error_us")] == 5.5 and row[COLUMNS.index("enc_ok")] == 0.0


def _named_compares(tree: ast.AST, names: set[str]) -> list[int]:
    """Lines that compare something with one of ``names`` as a string (``==``, ``!=``, ``in``, ``not in``)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for side in (node.left, *node.comparators):
                values = side.elts if isinstance(side, ast.Tuple | ast.List | ast.Set) else [side]
                if any(isinstance(v, ast.Constant) and v.value in names for v in values):
                    lines.append(node.lineno)
    return lines


def test_profile_and_clock_names_are_compared_only_where_they_are_parsed():
    """``Profile`` and ``Pacing`` own every decision: no module but the two that parse them compares a
    profile's or a clock's name as a string (``direct`` and ``auto`` included)."""
    from hilservo.shared.pacing import AUTO, DIRECT, Pacing
    from hilservo.shared.profiles import PROFILES

    names = {p.value for p in Pacing} | set(PROFILES) | {DIRECT, AUTO}
    parsers = {ROOT / "hilservo/shared/pacing.py", ROOT / "hilservo/shared/profiles.py"}
    tools = [p for p in (ROOT / "tools").iterdir() if p.is_file() and p.read_text().startswith("#!/usr/bin/env python")]
    found = [f"{p.relative_to(ROOT)}:{line}" for p in files("hilservo") + files("firmware_sim") + tools
             if p not in parsers for line in _named_compares(ast.parse(p.read_text()), names)]
    assert found == []
    assert _named_compares(ast.parse("if mode in ('lockstep', 'direct'): pass"), names) == [1]
