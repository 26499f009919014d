"""hilservo: hardware-in-the-loop servo control over CAN.

Reproduces the rig of Yao, Al-Majed and Tomizuka, "High-performance robust motion control of machine
tools: an adaptive robust control approach and comparative experiments" (IEEE/ASME Trans. Mechatronics,
1997): a DSP servo loop at 0.4 ms on an X-Y table, here with a CAN bus between controller and drive.
"""

import importlib.metadata
import os
import sys

# python-can imports asammdf (and pandas, about 0.6 s) at ``import can`` wherever asammdf is installed; the
# rig's processes never write MF4, so they start without it. MF4 output runs in a process of its own
# (hilservo.bus.logfiles.in_mf4_process), started with HILSERVO_MF4=1. (None in sys.modules: "not installed".)
if os.environ.get("HILSERVO_MF4") != "1" and "can" not in sys.modules:
    sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]

try:
    __version__ = importlib.metadata.version("hilservo")  # from the git tag it was built at (setuptools-scm)
except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
