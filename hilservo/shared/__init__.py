"""The layer both processes share, and the only part of hilservo that firmware-sim imports: the protocol
(``protocol``, ``codes``, ``profiles``, the CiA 402 numbers, codecs and EDS in ``cia402``), the bus beneath
it (``transport``, ``ownframes``), time (``pacing``: the clock as a value and the period; ``waiting``;
``scheduling``), the scenario and experiment file checks (``schema``) and the options both command lines
take (``options``). It imports nothing of hilservo outside itself; each profile names the controller's and
the emulator's implementation by module and class, loaded only by the side that asks.
"""
