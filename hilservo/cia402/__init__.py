"""The CANopen CiA 402 profile: cyclic synchronous torque (CST) on an off-the-shelf servo drive.

The drive is the paper's amplifier in current (torque) mode plus the encoder; the servo law stays in the
master. ``objects`` holds the profile's numbers (object indices, controlword and statusword, COB-IDs,
error codes, the torque scale), ``eds`` writes the device's EDS (``dbc/hilservo_cia402.eds``), ``codec``
the precompiled struct codec of the cyclic PDOs, ``dbcgen`` the inspection DBC, and ``link`` the master
(NMT master and SYNC producer) behind the same interface as the DBC profile's ``DbcLink``.
"""
