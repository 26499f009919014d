"""The state commands from another terminal: estop, reset, against a running firmware-sim."""

import sys

import children
import pytest

from hilservo.loop.dbc_link import DbcLink
from hilservo.loop.link import DriveFault
from hilservo.rig.processes import start_drive
from hilservo.shared import codes
from hilservo.shared.pacing import Pacing
from hilservo.shared.protocol import default_protocol
from hilservo.shared.transport import open_bus


def cli(spec, *args):
    return children.run([sys.executable, "-m", "hilservo", *args, "--interface", spec.interface,
                         "--channel", spec.channel, "--port", str(spec.options["port"])], timeout=60)


@pytest.mark.slow
@pytest.mark.host
def test_estop_then_reset(local_bus):
    drive = start_drive(local_bus, None, Pacing.REALTIME, None)
    bus = open_bus(local_bus)
    try:
        link = DbcLink(bus, default_protocol(), 0.1)
        assert link.wait_state(codes.ENABLED, 5.0, resend=1)
        out = cli(local_bus, "estop")
        assert out.returncode == 0 and "confirmed" in out.stdout, out.stderr
        assert link.wait_state(codes.FAULT, 2.0)
        assert default_protocol().reason_name(link.drive_state[1]) == "ESTOP"
        with pytest.raises(DriveFault, match="FAULT"):  # ENABLE is refused until a reset
            link.wait_state(codes.ENABLED, 0.5, resend=1)
        out = cli(local_bus, "reset")
        assert out.returncode == 0 and "confirmed" in out.stdout
        assert link.wait_state(codes.DISABLED, 2.0)
    finally:
        bus.shutdown()
        code, stdout, _ = drive.stop()
    assert code == 0 and '"fault_reason": "NONE"' in stdout
