"""The planner's tree walk compiled (the code is in kernels.py; this module holds the layout
its arrays share with decmcts_compiled.py): `DecMCTS._grow` (select, expand, roll out, sample
teammates, score, back up) for a batch of rollouts in one call, on a tree held in numpy arrays.

It makes the very choices `DecMCTS._grow` makes, bit for bit: the same random stream (Python's
Mersenne Twister, mersenne.py), the same floats (every value it reads was computed by the Python
side, or is a comparison, a sum or a libm call in the same order), the same tie-breaks. What it
cannot compute exactly it asks for: a call returns a "missing" code (a pose's legal moves, a
cell's ring, a hotspot move too close to call, a task camera's footprint, a teammate field under
the exact MI, a cell's footprints) and the
caller fills the table and calls again. A miss before scoring undoes nothing, because nothing was
written (the random state is put back); a miss in scoring resumes where it stopped.
decmcts_compiled.py is the Python side; tests/test_walk_kernel.py plays it against `DecMCTS`
through whole missions.
"""

from __future__ import annotations

from . import rollout_kernel

# rows of the tree's int array
PARENT, ACTION, POSE, CELL, DEPTH, FIRST, LAST, NEXT, NCH, UNT, TL, PLAYS, SEQLEN = range(13)
TREE_ROWS = 13
N, S, BEST = range(3)  # rows of the tree's float array
# meta: counters shared with the caller, and a rollout's state while it waits for a table
M_SIZE, M_EVALS, M_EPOCH, M_STAMP, M_TOP, M_ARG0, M_ARG1, M_DONE = range(8)
M_PLEN, M_NC, M_PEND, M_PEND_N, M_EXP, M_SLOT, M_XPAR, M_XPOSE = range(8, 16)
META = 16
# the walk's parameters, as floats
P_GAMMA, P_CP, P_EPS, P_STEP, P_FOLLOW, P_GOAL, P_MOMENTUM, P_GAIN_POT, P_GAIN_DELTA = range(9)
# what a call returns
DONE, NEED_MOVES, NEED_RING, NEED_GOAL, NEED_FIELD, NEED_FOOTPRINT, NEED_LOOK = range(7)
EXACT = rollout_kernel.EXACT_MODE
CLOSE = 1e-12  # relative gap under which a hotspot move is left to Python's math.dist


def kernels():
    """(grow, store_field, slot_of), compiled (kernels.py; numba imported on first use)."""
    from . import kernels as k

    return k.grow, k.store_field, k.slot_of
