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

# The layer firmware_sim shares with the controller: the protocol, its codes and profiles, the transport,
# the clocks and real-time settings, configuration checks, the shared command-line options, and the CiA 402
# object dictionary's numbers and codecs. Nothing of the controller, its laws, loop, runs or analysis.
SHARED = ("hilservo.bus.protocol", "hilservo.bus.codes", "hilservo.bus.profiles", "hilservo.bus.transport",
          "hilservo.bus.ownframes",
          "hilservo.rt.clock", "hilservo.rt.pacing", "hilservo.rt.scheduling", "hilservo.config",
          "hilservo.cli.args", "hilservo.cia402.objects", "hilservo.cia402.codec", "hilservo.cia402.eds")
PACKAGES = ("hilservo", "hilservo.bus", "hilservo.rt", "hilservo.cli", "hilservo.cia402", "hilservo.dbc")  # dbc: data
TRANSPORT = ("can", "canopen", "cantools")

# Each part of hilservo and what of hilservo (and of the bus libraries) it may import.
PURE = {
    # step objects: numbers in, numbers out; no bus, no loop, no runs
    "hilservo/controllers": ("hilservo.controllers",),
    "hilservo/motion": ("hilservo.motion", "hilservo.config",
                        "hilservo.controllers.base"),  # the paper's J_id, B_id: can the amplifiers follow a path?
    "hilservo/analysis/indexes.py": (),
    # identification: the excitation law, the model and the estimators (the runs are in ident/session.py)
    "hilservo/ident/program.py": ("hilservo.motion", "hilservo.controllers.base"),
    "hilservo/ident/model.py": (),
    "hilservo/ident/estimate.py": ("hilservo.ident.model", "hilservo.ident.program"),
    "firmware_sim/plant.py": (),
    "firmware_sim/drive.py": ("firmware_sim.plant", "firmware_sim.scenario", "hilservo.bus.codes"),
}


def imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names if node.module in ("hilservo", *PACKAGES))
    return names


def files(part: str) -> list[Path]:
    p = ROOT / part
    return sorted(p.rglob("*.py")) if p.is_dir() else [p]


def ours(name: str) -> bool:
    return name.split(".")[0] in ("hilservo", "firmware_sim")


def allowed(name: str, allow: tuple) -> bool:
    return name in PACKAGES or any(name == a or name.startswith(a + ".") for a in allow)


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
            if name.startswith("hilservo"):
                assert allowed(name, SHARED), f"{path.relative_to(ROOT)} imports {name}, outside the shared layer"


def _loaded(*modules: str) -> list[str]:
    code = ("import importlib, json, sys\n"
            f"for m in {list(modules)!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(out.stdout)


def test_the_running_emulator_loads_nothing_of_the_controller():
    """Importing firmware-sim's whole process (both profiles' nodes) loads only the shared layer of hilservo."""
    loaded = _loaded("firmware_sim.cli", "firmware_sim.node", "firmware_sim.cia402_node", "firmware_sim.clocks")
    outside = [m for m in loaded if m.startswith("hilservo") and not allowed(m, SHARED)]
    assert outside == []


def test_the_laws_load_no_bus():
    loaded = _loaded("hilservo.controllers.pd", "hilservo.controllers.dob", "hilservo.controllers.arc",
                     "hilservo.controllers.plugins", "hilservo.motion")
    assert [m for m in loaded if m.split(".")[0] in TRANSPORT] == []
    assert [m for m in loaded if ours(m) and not allowed(m, ("hilservo.controllers", "hilservo.motion",
                                                             "hilservo.config"))] == []


def test_the_shared_layer_is_what_the_docs_name():
    """Every module of SHARED exists, and the architecture page names the same list."""
    for name in SHARED:
        assert (ROOT / (name.replace(".", "/") + ".py")).exists(), name
    page = (ROOT / "docs" / "architecture.md").read_text()
    for name in SHARED:
        assert f"`{name}`" in page, f"docs/architecture.md does not name {name}"


def test_the_console_is_not_in_the_cycle():
    """The console reads the run's file and hears the bus: it loads no law, no cycle loop, no run, and no
    link until a person e-stops or resets (``Profile.state_command``, as ``hilservo estop`` does)."""
    forbidden = ("hilservo.controllers", "hilservo.loop.cycle", "hilservo.loop.link", "hilservo.loop.dbc_link",
                 "hilservo.cia402.link", "hilservo.rig", "hilservo.ident")
    for path in files("hilservo/console"):
        for name in imports(path):
            assert not any(name == f or name.startswith(f + ".") for f in forbidden), \
                f"{path.relative_to(ROOT)} imports {name}"
    loaded = _loaded("hilservo.console.server", "hilservo.cli.console")
    assert [m for m in loaded if any(m == f or m.startswith(f + ".") for f in forbidden)] == []
