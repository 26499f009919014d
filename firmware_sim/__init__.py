"""firmware_sim: the emulated drive-and-table, a process of its own on the CAN bus.

It knows the protocol (``hilservo.shared.protocol``, read from the DBC) and the transport layer, never the
controller: nothing here imports ``hilservo.controllers`` or the controller's runners.
"""
