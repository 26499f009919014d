"""The layering the README promises: controllers never import the bus; the plant never imports the controller."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_controllers_are_transport_free():
    for path in (ROOT / "hilservo" / "controllers").glob("*.py"):
        for name in imports(path):
            assert not (name == "can" or name.startswith("can.") or "transport" in name or "links" in name
                        or name.startswith("firmware_sim")), f"{path.name} imports {name}"
    for module in ("controllers/zpetc", "motion/trajectory", "analysis/indexes"):
        for name in imports(ROOT / "hilservo" / f"{module}.py"):
            assert name != "can" and not name.startswith("firmware_sim"), f"{module} imports {name}"


def test_plant_and_drive_are_pure():
    for module in ("plant", "drive"):
        for name in imports(ROOT / "firmware_sim" / f"{module}.py"):
            assert name != "can" and not name.startswith("hilservo"), f"{module} imports {name}"


def test_firmware_sim_never_imports_the_controller():
    controller_side = ("hilservo.controllers", "hilservo.loop.cycle", "hilservo.controllers.zpetc", "hilservo.motion.trajectory",
                       "hilservo.rig.runs", "hilservo.rig.experiment", "hilservo.loop.links", "hilservo.verify.bench_cycle")
    for path in (ROOT / "firmware_sim").glob("*.py"):
        for name in imports(path):
            assert not name.startswith(controller_side), f"{path.name} imports {name}"
