"""Identification of an unknown machine over the bus (``hilservo identify``): what the paper did off-line by
least squares before any experiment (Section V-A), done by the rig against whatever drive is on the bus.

- ``program``: the excitation, a pure step law with its own schedule and safe envelope (it never sees the
  bus, so it runs in direct, lockstep, paced and strict real time, over the DBC profile and CiA 402);
- ``model``: the exact sampled frequency response of the axis model (amplifier lag, two-mass axis);
- ``estimate``: the estimates, each with its uncertainty, from the run's signal log alone;
- ``report``: ``identified.toml`` in the scenario schema, ``identification.json``, the Bode figure;
- ``design``: the controllers built from an identified file, as Section V builds them from J_id and B_id.
"""
