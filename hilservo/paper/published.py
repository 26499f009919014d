"""The paper's own results: Tables I and II of Yao, Al-Majed and Tomizuka (1997), as printed.

Per set and controller: (e_xM, e_yM, L2[e_x], L2[e_y]) in um, (L2[u_x], L2[u_y]) in V, (c_xu, c_yu);
``None`` where the paper prints "unstable".
"""

from __future__ import annotations

ROWS = ("e_x_max_um", "e_y_max_um", "l2_e_x_um", "l2_e_y_um", "l2_u_x_v", "l2_u_y_v", "c_u_x", "c_u_y")
ROW_LABELS = ("e_xM (um)", "e_yM (um)", "L2[e_x] (um)", "L2[e_y] (um)", "L2[u_x] (V)", "L2[u_y] (V)",
              "c_xu", "c_yu")


def _cells(*values):
    return dict(zip(ROWS, values))


TABLE_I = {
    1: {"arc": _cells(2.91, 2.82, 0.83, 0.90, 2.61, 2.85, 0.22, 0.25),
        "dob": _cells(5.81, 6.30, 1.47, 1.81, 2.59, 2.83, 0.14, 0.16),
        "pd": _cells(18.8, 27.3, 14.4, 15.9, 2.60, 2.83, 0.14, 0.16)},
    2: {"arc": _cells(2.57, 2.54, 0.77, 0.86, 2.61, 2.83, 0.22, 0.25),
        "dob": _cells(4.41, 5.70, 1.36, 1.61, 2.59, 2.81, 0.14, 0.16),
        "pd": _cells(9.53, 18.9, 6.00, 9.06, 2.60, 2.82, 0.14, 0.17)},
    3: {"arc": _cells(12.6, 8.64, 1.28, 1.28, 2.62, 2.86, 0.22, 0.25),
        "dob": _cells(21.0, 18.3, 2.60, 3.15, 2.60, 2.84, 0.14, 0.17),
        "pd": _cells(157, 132, 94.0, 83.1, 2.60, 2.82, 0.14, 0.17)},
}

UNSTABLE = _cells(*([None] * 8))

TABLE_II = {
    4: {"arc": _cells(2.7, 2.6, 0.7, 1.0, 2.37, 3.0, 0.20, 0.24),
        "dob": _cells(4.0, 5.6, 1.0, 1.8, 2.36, 3.0, 0.13, 0.16)},
    5: {"arc": _cells(2.3, 2.1, 0.6, 0.7, 2.60, 2.85, 0.22, 0.25),
        "dob": _cells(3.7, 5.5, 1.2, 1.6, 2.59, 2.83, 0.14, 0.17)},
    6: {"arc": _cells(2.2, 1.95, 0.4, 0.5, 1.06, 1.47, 0.35, 0.42),
        "dob": _cells(2.2, 4.1, 0.6, 1.2, 1.05, 1.45, 0.26, 0.32)},
    7: {"arc": _cells(3.3, 3.2, 1.1, 0.9, 2.59, 2.83, 0.12, 0.14),
        "dob": UNSTABLE},
    8: {"arc": _cells(3.3, 2.8, 0.9, 0.8, 2.60, 2.83, 0.14, 0.17),
        "dob": _cells(23.1, 53.8, 7.4, 17.5, 2.59, 2.87, 0.06, 0.08)},
}

TABLES = {1: TABLE_I, 2: TABLE_II}


def paper_cells(set_number: int) -> dict:
    for table in TABLES.values():
        if set_number in table:
            return table[set_number]
    raise KeyError(set_number)


def our_cells(summary: dict) -> dict:
    """A run's summary in the paper's rows (None where the run was unstable; a diverging run that completed
    keeps its numbers: ``format_table`` marks them)."""
    if not summary.get("stable") and summary.get("stability", {}).get("verdict") != "diverging":
        return dict(UNSTABLE)
    x, y = summary["axes"]["x"], summary["axes"]["y"]
    return _cells(x["e_max_um"], y["e_max_um"], x["l2_e_um"], y["l2_e_um"], x["l2_u_v"], y["l2_u_v"],
                  x["c_u"], y["c_u"])
