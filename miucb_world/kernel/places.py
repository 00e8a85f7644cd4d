"""How a place is written for a person: in metres, as the plots draw it, with the grid cell in
brackets where a cell is meant (`(1.0, 21.0) m [cell (0, 10)]`: the cell's centre, then its
column and row). Flat cell indices stay in the machine-readable outputs (JSON, the ledger)."""

from __future__ import annotations

from collections.abc import Sequence


def metres(pose: Sequence[float]) -> str:
    """A position: `(5.8, 5.8) m`."""
    return f"({pose[0]:.1f}, {pose[1]:.1f}) m"


def cell_place(c: int, nx: int, cell: float) -> str:
    """Flat cell `c` of a grid `nx` cells wide with `cell`-metre cells: its centre in metres and
    its (column, row)."""
    i, j = c % nx, c // nx
    return f"{metres(((i + 0.5) * cell, (j + 0.5) * cell))} [cell ({i}, {j})]"
