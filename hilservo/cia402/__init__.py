"""The CANopen CiA 402 profile on the controller's side: cyclic synchronous torque (CST) or position (CSP) on
an off-the-shelf servo drive.

The drive is the paper's amplifier in current (torque) mode plus the encoder; the servo law stays in the
master. ``link`` is the master (NMT master and SYNC producer) behind the same interface as the DBC
profile's ``DbcLink``, ``dbcgen`` writes the inspection DBC and ``controlwords`` the state commands from a
terminal. What both sides know (the object dictionary's numbers, the EDS, the PDO codecs, the bus load) is
in ``hilservo.shared.cia402``.
"""
