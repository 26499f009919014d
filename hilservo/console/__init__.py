"""``hilservo console``: the paper's PC, a page in the browser beside the rig, never in its cycle.

- ``live``: the runs folder and a run's memory-mapped ``signals.npy``, read as the controller writes it;
- ``monitor``: the bus, heard and never spoken on: the drive's state and fault, the load;
- ``control``: runs started as processes of their own, the controlled stop, e-stop and reset on the bus;
- ``tuning``: the gains the page may set, and their bounds;
- ``server``: the HTTP server, its rules (token, Host, Origin) and its API; ``static/`` the page (uPlot).
"""
