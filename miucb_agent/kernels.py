"""The planner's compiled code (numba), in one module so that numba's on-disk cache, keyed by
this file, is made again whenever any of it changes: a cached function holds the code of the
ones it calls and the constants it reads, so those are defined here too. Importing it imports
numba; it is imported when the first planner is built, so commands that never plan do not pay
numba's import. Every function is compiled on its first call and cached beside this file
(`cache=True`).

- the rollout scorers (what `rollout_kernel.py` wraps);
- Python's Mersenne Twister (what `mersenne.py` wraps);
- the tree walk (what `decmcts_compiled.py` drives): it makes the very choices
  `DecMCTS._grow` makes, bit for bit (the same random stream, the same floats: every value it
  reads was computed by the Python side, or is computed with the same operations in the same
  order, and the same tie-breaks). What it cannot compute exactly it asks for: a call returns a
  "missing" code (a pose's legal moves, a cell's ring, a hotspot move too close to call, a task
  camera's footprint, a teammate field under the exact MI, a cell's footprints) and the caller
  fills the table and calls again. A miss before scoring undoes nothing, because nothing was
  written (the random state is put back); a miss in scoring resumes where it stopped.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# Everything the compiled code reads is defined in this file, so that numba's cache, keyed
# by it, is made again when any of it changes (decmcts_compiled.py uses the same names).
N = 624  # Mersenne Twister state words (mersenne.py); state[N] is the next word's index
MODES = {"info": 0, "expectimax": 1, "mi_ucb": 2, "mi_ucb_exact": 3}  # CellValues.kind
EXACT = MODES["mi_ucb_exact"]
# the tree walk's arrays:
# rows of the tree's int array
PARENT, ACTION, POSE, CELL, DEPTH, FIRST, LAST, NEXT, UNT, TL, PLAYS, SEQLEN = range(12)
TREE_ROWS = 12
NV, S, BEST = range(3)  # rows of the tree's float array (n, s, best)
# meta: counters shared with the caller, and a rollout's state while it waits for a table
M_SIZE, M_EVALS, M_EPOCH, M_STAMP, M_TOP, M_ARG0, M_ARG1, M_DONE = range(8)
M_PLEN, M_NC, M_PEND, M_PEND_N, M_EXP, M_SLOT, M_XPAR, M_XPOSE = range(8, 16)
META = 16
# the walk's parameters, as floats
P_GAMMA, P_CP, P_EPS, P_STEP, P_FOLLOW, P_GOAL, P_MOMENTUM, P_GAIN_POT, P_GAIN_DELTA = range(9)
# what a call returns
DONE, NEED_MOVES, NEED_RING, NEED_GOAL, NEED_FIELD, NEED_FOOTPRINT, NEED_LOOK = range(7)
CLOSE = 1e-12  # relative gap under which a hotspot move is left to Python's math.dist

# ---- rollout scorers ----------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def accumulate(cells, table, idx, lm, g2l, acc, touched, mode, n):
    """The own looks' log-miss per window cell, into acc (scout looks at j, task looks at
    j + n), added in the order `np.bincount` adds them, so the same per-cell sums; touched
    lists the cells in acc. Returns (cells in acc, of which scout cells), or (-1, c) if cell
    c's footprints are not in `table` yet. table[c] = (scout start, scout length, task start,
    task length) into idx/lm (grid cells seen, their log-miss), start -1 if not filled; g2l
    maps a grid cell to its window index (-1 outside)."""
    for c in cells:
        if table[c, 0] < 0:
            return -1, c
    nt = 0
    ns = 0
    for s in range(2):  # 0: scout looks, 1: task looks (cell j + s*n)
        if s == 0 and mode == 1:  # expectimax values confirmations only
            continue
        if s == 1 and mode == 0 and ns > 0:  # a scout under 'info': information only
            continue
        for c in cells:
            start, length = table[c, 2 * s], table[c, 2 * s + 1]
            for k in range(start, start + length):
                j = g2l[idx[k]]
                if j < 0:
                    continue
                j += s * n
                if acc[j] == 0.0:  # first look at j (a log-miss is < 0)
                    touched[nt] = j
                    nt += 1
                acc[j] += lm[k]
        if s == 0:
            ns = nt
    return nt, ns


@numba.njit(cache=True, nogil=True)
def score(cells, table, idx, lm, g2l, fa, fb, av, acc, touched, mode, delta):
    """(f_a, f_b, -1) for the rollout through grid cells `cells`, or (0, 0, c) if cell c's
    footprints are not in `table` yet (see `accumulate`). fa/fb rows: w_scout, z, base of each
    field, per window cell; av: the window cells' CGF weight a. acc/touched: scratch of
    2 x window cells, left zeroed."""
    n = av.shape[0]
    nt, ns = accumulate(cells, table, idx, lm, g2l, acc, touched, mode, n)
    if nt < 0:  # ns is then the cell whose footprints are missing
        return 0.0, 0.0, ns
    none = np.zeros((0, 1, 1))
    ra, rb = fold(acc, touched, nt, ns, n, fa, none, none, touched[:0], av, av, fb, av, mode,
                  delta, False, True)
    for t in range(nt):
        acc[touched[t]] = 0.0
    return ra, rb, -1


@numba.njit(cache=True, nogil=True)
def score_exact(cells, table, idx, lm, pv, g2l, fa, fb, av, acc, touched, cnt, pmf,
                delta):
    """`score` under mi_ucb_exact: the information term from the own scout looks'
    seen-count pmf per cell (built look by look in pose order, as
    `objectives.plan_footprint(counts=True)` does) against the fields' gain rows: fa/fb
    rows 0..A-1 the gain of a = 1..A own looks that see the cell, then z and base. pv: each
    footprint entry's P(visible). cnt/pmf: scratch per window cell (looks so far, the pmf),
    left zeroed; the caller keeps len(cells) <= A."""
    for c in cells:
        if table[c, 0] < 0:
            return 0.0, 0.0, c
    zr = fa.shape[0] - 2
    ns = 0
    for c in cells:
        start, length = table[c, 0], table[c, 1]
        for k in range(start, start + length):
            j = g2l[idx[k]]
            if j < 0:
                continue
            m = cnt[j]
            if m == 0:
                touched[ns] = j
                ns += 1
                pmf[j, 0] = 1.0
            v = pv[k]
            w = 1.0 - v
            for a in range(m + 1, 0, -1):
                pmf[j, a] = pmf[j, a] * w + pmf[j, a - 1] * v
            pmf[j, 0] = pmf[j, 0] * w
            cnt[j] = m + 1
    sa = 0.0
    sb = 0.0
    for t in range(ns):
        j = touched[t]
        for a in range(1, cnt[j] + 1):
            x = pmf[j, a]
            sa += x * fa[a - 1, j]
            sb += x * fb[a - 1, j]
            pmf[j, a] = 0.0
        pmf[j, 0] = 0.0
        cnt[j] = 0
    nt = 0
    for c in cells:  # the task looks: the CGF's gain, as under mi_ucb
        start, length = table[c, 2], table[c, 3]
        for k in range(start, start + length):
            j = g2l[idx[k]]
            if j < 0:
                continue
            if acc[j] == 0.0:
                touched[nt] = j
                nt += 1
            acc[j] += lm[k]
    ga = 0.0
    gb = 0.0
    for t in range(nt):
        u = touched[t]
        m = math.exp(acc[u])
        w = av[u]
        ga += math.log1p(w - fa[zr, u] * m) - fa[zr + 1, u]
        gb += math.log1p(w - fb[zr, u] * m) - fb[zr + 1, u]
        acc[u] = 0.0
    return sa + delta * ga, sb + delta * gb, -1


@numba.njit(cache=True, nogil=True)
def team_logmiss(rows, combo, j):
    """The teammates' joint log-miss at window cell j: their rows added in teammate order."""
    total = 0.0
    for r in range(combo.shape[0]):
        total += rows[r, combo[r], j]
    return total


@numba.njit(cache=True, nogil=True)
def fold(acc, touched, nt, ns, n, fa, ds, dt, combo, info, zw, fb, av, mode, delta, lazy,
         both):
    """The accumulated own looks folded with two teammate fields: (f_a, f_b), f_b only if
    `both` (else 0). fb is packed (rows w_scout, z, base); so is fa, unless `lazy`: then f_a's
    field is made only where the rollout looks, from the teammates' dense window log-miss rows,
    ds[t, combo[t]] (scout) and dt (task), added in teammate order, then exp (the ops and order
    of `KernelScoredDecMCTS._packed_field`; the C library's exp and log1p, as numerics.py's;
    exp(0) is 1 exactly, so a cell no teammate looks at skips it). zw: the z row's cell weight
    (open_p under expectimax and info, a under MI-UCB); info: the scout row's."""
    ra = 0.0
    rb = 0.0
    if mode == 1 or (mode == 0 and ns == 0):  # expectimax, or 'info' for a task-only robot
        for t in range(nt):
            j = touched[t]
            if j >= n:
                u = j - n
                e = math.expm1(acc[j])
                if lazy:
                    lt = team_logmiss(dt, combo, u)
                    ra -= (math.exp(lt) if lt != 0.0 else 1.0) * zw[u] * e
                else:
                    ra -= fa[1, u] * e
                if both:
                    rb -= fb[1, u] * e
    else:  # MI-UCB: information plus delta x the CGF's gain; a scout under 'info' summed
        # no task looks, so its CGF part is 0 and this is its information alone
        sa = 0.0
        sb = 0.0
        ga = 0.0
        gb = 0.0
        for t in range(nt):
            j = touched[t]
            if j < n:
                e = math.expm1(acc[j])
                if lazy:
                    ls = team_logmiss(ds, combo, j)
                    sa -= (math.exp(ls) if ls != 0.0 else 1.0) * info[j] * e
                else:
                    sa -= fa[0, j] * e
                if both:
                    sb -= fb[0, j] * e
            else:
                u = j - n
                m = math.exp(acc[j])
                w = av[u]
                if lazy:
                    lt = team_logmiss(dt, combo, u)
                    z = (math.exp(lt) if lt != 0.0 else 1.0) * zw[u]
                    ga += math.log1p(w - z * m) - math.log1p(w - z)
                else:
                    ga += math.log1p(w - fa[1, u] * m) - fa[2, u]
                if both:
                    gb += math.log1p(w - fb[1, u] * m) - fb[2, u]
        ra = sa + delta * ga
        rb = sb + delta * gb
    return ra, rb


@numba.njit(cache=True, nogil=True)
def score_lazy(cells, table, idx, lm, g2l, ds, dt, combo, info, zw, fb, av, acc, touched,
               mode, delta):
    """`score` against a sampled field made only where the rollout looks (`fold`, lazy)."""
    n = av.shape[0]
    nt, ns = accumulate(cells, table, idx, lm, g2l, acc, touched, mode, n)
    if nt < 0:  # ns is then the cell whose footprints are missing
        return 0.0, 0.0, ns
    ra, rb = fold(acc, touched, nt, ns, n, fb, ds, dt, combo, info, zw, fb, av, mode, delta,
                  True, True)
    for t in range(nt):
        acc[touched[t]] = 0.0
    return ra, rb, -1


@numba.njit(cache=True, nogil=True)
def score_lazy_many(cells, table, idx, lm, g2l, ds, dt, combos, info, zw, fb, av, acc,
                    touched, mode, delta, out):
    """f_a of one own plan against each teammate combo (a row of `combos`), into out: the
    own looks accumulated once. -1, or a cell whose footprints are missing."""
    n = av.shape[0]
    nt, ns = accumulate(cells, table, idx, lm, g2l, acc, touched, mode, n)
    if nt < 0:  # ns is then the cell whose footprints are missing
        return ns
    for k in range(combos.shape[0]):
        out[k] = fold(acc, touched, nt, ns, n, fb, ds, dt, combos[k], info, zw, fb, av, mode,
                      delta, True, False)[0]
    for t in range(nt):
        acc[touched[t]] = 0.0
    return -1


@numba.njit(cache=True, nogil=True)
def union(idx, w, acc, seen, touched, out_i, out_w):
    """`objectives._union`'s bincount and flatnonzero without the full-grid passes: the
    weights w added per cell of idx in input order (as `np.bincount` adds them, so the same
    sums), the cells with a nonzero sum into out_i ascending, their sums into out_w. acc, seen
    (per grid cell) and touched are scratch, left zeroed. Returns how many were written."""
    m = 0
    for k in range(len(idx)):
        c = idx[k]
        if not seen[c]:
            seen[c] = 1
            touched[m] = c
            m += 1
        acc[c] += w[k]
    cells = np.sort(touched[:m])
    out = 0
    for c in cells:
        if acc[c] != 0.0:
            out_i[out] = c
            out_w[out] = acc[c]
            out += 1
        acc[c] = 0.0
        seen[c] = 0
    return out


# ---- Python's Mersenne Twister ------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def genrand(st):
    """The next 32-bit output (CPython's genrand_uint32)."""
    mti = np.int64(st[N])
    if mti >= N:
        upper, lower, a = np.uint64(0x80000000), np.uint64(0x7FFFFFFF), np.uint64(0x9908B0DF)
        one = np.uint64(1)
        for kk in range(N):
            y = (st[kk] & upper) | (st[(kk + 1) % N] & lower)
            v = st[(kk + 397) % N] ^ (y >> one)
            if y & one:
                v ^= a
            st[kk] = v
        mti = 0
    y = st[mti]
    st[N] = np.uint64(mti + 1)
    y ^= y >> np.uint64(11)
    y ^= (y << np.uint64(7)) & np.uint64(0x9D2C5680)
    y ^= (y << np.uint64(15)) & np.uint64(0xEFC60000)
    y ^= y >> np.uint64(18)
    return y & np.uint64(0xFFFFFFFF)


@numba.njit(cache=True, nogil=True)
def rand(st):
    """random.random(): 53 bits from two outputs."""
    a = genrand(st) >> np.uint64(5)
    b = genrand(st) >> np.uint64(6)
    return (float(a) * 67108864.0 + float(b)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, nogil=True)
def below(st, n):
    """random._randbelow(n) for 0 < n < 2**32: getrandbits(n.bit_length()) until < n."""
    k = 0
    m = n
    while m:
        k += 1
        m >>= 1
    shift = np.uint64(32 - k)
    r = int(genrand(st) >> shift)
    while r >= n:
        r = int(genrand(st) >> shift)
    return r


@numba.njit(cache=True, nogil=True)
def shuffle(st, x, length):
    """random.shuffle of x[:length] in place."""
    for i in range(length - 1, 0, -1):
        j = below(st, i + 1)
        t = x[i]
        x[i] = x[j]
        x[j] = t


# ---- the tree walk ------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def bisect_right(cum, n, r):
    """`bisect.bisect_right(cum[:n], r)`."""
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if r < cum[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@numba.njit(cache=True, nogil=True)
def draw_combo(st, tm_cum, tm_np, combo):
    """`DecMCTS._sample_combo`: one plan per teammate, in teammate order, from their CDFs."""
    for t in range(len(tm_np)):
        combo[t] = bisect_right(tm_cum[t], tm_np[t], rand(st))


@numba.njit(cache=True, nogil=True)
def draw_combos(st, tm_cum, tm_np, out):
    """`draw_combo` for each row of out, in order (the q update's teammate samples)."""
    for k in range(out.shape[0]):
        draw_combo(st, tm_cum, tm_np, out[k])


@numba.njit(cache=True, nogil=True)
def ranked(p, epoch, pm_n, pm_c, hcell, rk_epoch, rk):
    """Pose p's legal moves best potential first, stable (Python's sorted), per epoch."""
    if rk_epoch[p] != epoch:
        for j in range(pm_n[p]):
            hj = hcell[pm_c[p, j]]
            pos = j
            while pos > 0 and hcell[pm_c[p, rk[p, pos - 1]]] < hj:
                rk[p, pos] = rk[p, pos - 1]
                pos -= 1
            rk[p, pos] = j
        rk_epoch[p] = epoch


@numba.njit(cache=True, nogil=True)
def by_heading(p, a, pm_n, pm_a):
    for j in range(pm_n[p]):
        if pm_a[p, j] == a:
            return j
    return -1


@numba.njit(cache=True, nogil=True)
def toward(p, g, pm_n, pm_p, pose_xy, goal_xy, rk, step):
    """`DecMCTS._toward`: -1 once within one primitive of hotspot g, else the move
    (index into p's moves) that gets closest; -2 when naive distances are too close
    to call against math.dist's."""
    tx, ty = goal_xy[g, 0], goal_xy[g, 1]
    dx, dy = pose_xy[p, 0] - tx, pose_xy[p, 1] - ty
    d = np.sqrt(dx * dx + dy * dy)
    if abs(d - step) <= CLOSE * step:
        return -2
    if d <= step:
        return -1
    best, bd, second = -1, np.inf, np.inf
    for r in range(pm_n[p]):
        j = rk[p, r]
        q = pm_p[p, j]
        dx, dy = pose_xy[q, 0] - tx, pose_xy[q, 1] - ty
        e = np.sqrt(dx * dx + dy * dy)
        if e < bd:
            second, best, bd = bd, j, e
        elif e < second:
            second = e
    if second - bd <= CLOSE * bd:
        return -2
    return best


@numba.njit(cache=True, nogil=True)
def duct(node, ti, tf, gamma, c2, fmin, inv):
    """`decmcts.duct_select` over node's children (in creation order)."""
    plays = ti[PLAYS, node]
    total = 0.0
    j = ti[FIRST, node]
    while j >= 0:
        d = tf[NV, j] * gamma ** float(plays - ti[TL, j])
        if d <= 0.0:
            return j
        total += d
        j = ti[NEXT, j]
    log_t = np.log(total) if total > 1.0 else 0.0
    best, best_u = ti[FIRST, node], -np.inf
    j = ti[FIRST, node]
    while j >= 0:
        nj = tf[NV, j] * gamma ** float(plays - ti[TL, j])
        mean = (tf[S, j] / tf[NV, j] - fmin) * inv
        if mean > 1.0:
            mean = 1.0
        elif mean < 0.0:
            mean = 0.0
        u = mean + c2 * np.sqrt(log_t / nj)
        if u > best_u:
            best, best_u = j, u
        j = ti[NEXT, j]
    return best


@numba.njit(cache=True, nogil=True)
def mark(c, stamp, ring_start, ring_len, ring_cells, near):
    """near |= ring(c); False if c's ring is not in the table yet."""
    r0 = ring_start[c]
    if r0 < 0:
        return False
    for t in range(r0, r0 + ring_len[c]):
        near[ring_cells[t]] = stamp
    return True


@numba.njit(cache=True, nogil=True)
def slot_of(combo, nt, pool_key, ht):
    """The field pool's slot holding teammate combo[:nt], or -1."""
    mask = len(ht) - 1
    h = 7
    for t in range(nt):
        h = (h * 1000003 + combo[t]) & mask
    while ht[h] >= 0:
        k = ht[h]
        same = True
        for t in range(nt):
            if pool_key[k, t] != combo[t]:
                same = False
                break
        if same:
            return k
        h = (h + 1) & mask
    return -1


@numba.njit(cache=True, nogil=True)
def store_field(combo, slot, pool_key, ht):
    """Enter combo as the key of pool slot `slot` (the caller filled the slot)."""
    nt = len(combo)
    mask = len(ht) - 1
    h = 7
    for t in range(nt):
        h = (h * 1000003 + combo[t]) & mask
        pool_key[slot, t] = combo[t]
    while ht[h] >= 0:
        h = (h + 1) & mask
    ht[h] = slot


@numba.njit(cache=True, nogil=True)
def offer(acts, na, value, evals, top_val, top_ev, top_seq, top_len, top_n, meta):
    """`DecMCTS._offer`: a node's new best completion into the top-N if it ranks there.
    The top-N is kept unordered: the heap's keys (value, -evaluations) are distinct, so
    its minimum and its sorted order are the same either way."""
    count = meta[M_TOP]
    for t in range(count):
        if top_len[t] == na:
            same = True
            for i in range(na):
                if top_seq[t, i] != acts[i]:
                    same = False
                    break
            if same:
                return
    if count < top_n:
        k = count
        meta[M_TOP] = count + 1
    else:
        k = 0
        for t in range(1, count):
            if top_val[t] < top_val[k] or (top_val[t] == top_val[k] and
                                           top_ev[t] > top_ev[k]):
                k = t
        if not value > top_val[k]:
            return
    top_val[k] = value
    top_ev[k] = evals
    top_len[k] = na
    for i in range(na):
        top_seq[k, i] = acts[i]


@numba.njit(cache=True, nogil=True)
def look_rows(c, epoch, lk, lj, lp, lt, lhas, lepoch, lunseen, az, zz, cgf, dg):
    """`_LookGain._cell`: cell c's look rows for this epoch (lt: the gain of each footprint
    cell where lhas is 1, i.e. there is something to gain) and its whole gain on ground
    the path has not seen. lk[c] = (start, length) of c's footprint in lj (window cells)
    and lp (P(visible))."""
    if lepoch[c] == epoch:
        return
    g = 0.0
    for k in range(lk[c, 0], lk[c, 0] + lk[c, 1]):
        j, pj = lj[k], lp[k]
        aj, zj, q = az[j], zz[j], 1.0 - pj
        lhas[k] = 0
        if zj > 0.0:
            t = (math.log1p(aj - zj * q) - math.log1p(aj - zj)) if cgf else zj * pj
            lt[k] = t
            lhas[k] = 1
            g += t
    lunseen[c] = dg * g
    lepoch[c] = epoch


@numba.njit(cache=True, nogil=True)
def look_see(c, stamp, lk, lj, lp, seen_at, seen):
    """`_LookGain.see`: the path looks from cell c (its own miss there falls)."""
    for k in range(lk[c, 0], lk[c, 0] + lk[c, 1]):
        j = lj[k]
        q = 1.0 - lp[k]
        if seen_at[j] == stamp:
            seen[j] = seen[j] * q
        else:
            seen[j] = 1.0 * q
            seen_at[j] = stamp


@numba.njit(cache=True, nogil=True)
def look_value(c, stamp, lk, lj, lp, lt, lhas, lunseen, az, zz, cgf, dg, seen_at, seen):
    """`_LookGain.value`: the look's gain from cell c given what the path has seen."""
    k0, k1 = lk[c, 0], lk[c, 0] + lk[c, 1]
    disjoint = True
    for k in range(k0, k1):
        if seen_at[lj[k]] == stamp:
            disjoint = False
            break
    if disjoint:
        return lunseen[c]
    g = 0.0
    for k in range(k0, k1):
        j = lj[k]
        if seen_at[j] != stamp:
            if lhas[k]:
                g += lt[k]
            continue
        pj = lp[k]
        zj = zz[j] * seen[j]
        if zj > 0.0:
            if cgf:
                aj = az[j]
                g += math.log1p(aj - zj * (1.0 - pj)) - math.log1p(aj - zj)
            else:
                g += zj * pj
    return dg * g


@numba.njit(cache=True, nogil=True)
def look_pick(pose, prev, stamp, epoch, pm_n, pm_a, pm_c, rk, hcell, near, lk, lj, lp, lt,
              lhas, lepoch, lunseen, az, zz, cgf, dg, pot, momentum, seen_at, seen, vals,
              ok):
    """`_LookGain.pick`: the move with the best look gain plus `pot` x the potential,
    away from where the path has been; straight on when that is nearly as good. Returns
    the move's index, or -2 - c when cell c's footprint is not in the table yet."""
    nm = pm_n[pose]
    best, best_v = -1, -np.inf
    for r in range(nm):
        m = rk[pose, r]
        ok[m] = 0
        c = pm_c[pose, m]
        if near[c] == stamp:
            continue
        if lk[c, 0] < 0:
            return -2 - c
        look_rows(c, epoch, lk, lj, lp, lt, lhas, lepoch, lunseen, az, zz, cgf, dg)
        v = look_value(c, stamp, lk, lj, lp, lt, lhas, lunseen, az, zz, cgf, dg, seen_at,
                       seen)
        v += pot * hcell[c]
        vals[m] = v
        ok[m] = 1
        if v > best_v:
            best, best_v = m, v
    if best < 0:  # every move goes back near the path: the best potential
        return rk[pose, 0]
    if pm_a[pose, best] != prev:
        m2 = by_heading(pose, prev, pm_n, pm_a)
        if m2 >= 0 and ok[m2] and vals[m2] >= best_v - momentum * abs(best_v):
            best = m2
    return best


@numba.njit(cache=True, nogil=True)
def select_and_roll(st, snap, ti, tf, untried, seq, meta, fm,
                    pm_n, pm_a, pm_p, pm_c, pose_xy, rk_epoch, rk, gm_epoch, gm,
                    hcell, goal_xy, goal_cum, ngoals, ring_start, ring_len, ring_cells,
                    near, tm_cum, tm_np, nt, prm, gamma, c2, eps, step, epoch, dmax,
                    path, cells, acts, unt_s, combo, gain, lk, lj, lp, lt, lhas, lepoch,
                    lunseen, az, zz, cgf, seen_at, seen, vals, ok):
    """A rollout's path, cells and teammate draws (into the scratch arrays and meta),
    writing nothing to the tree: DONE, or what is missing (the caller puts the random
    state back)."""
    snap[:] = st
    fmin = fm[0] if fm[0] < fm[1] else 0.0
    inv = 1.0 / (fm[1] - fm[0]) if fm[0] < fm[1] else 1.0
    # ---- select, and expand one child (`DecMCTS._grow`'s first loop)
    node = 0
    path[0] = 0
    plen = 1
    pend, pend_n, expanded = -1, 0, 0
    node_pose, node_depth = ti[POSE, 0], ti[DEPTH, 0]
    while node_depth < dmax:
        if ti[UNT, node] < 0:  # first visit: its legal moves, shuffled
            if pm_n[node_pose] < 0:
                meta[M_ARG0] = node_pose
                return NEED_MOVES
            pend, pend_n = node, pm_n[node_pose]
            for j in range(pend_n):
                unt_s[j] = pm_a[node_pose, j]
            for i in range(pend_n - 1, 0, -1):  # random.shuffle
                j = below(st, i + 1)
                t = unt_s[i]
                unt_s[i] = unt_s[j]
                unt_s[j] = t
            left = pend_n
        else:
            left = ti[UNT, node]
        if left > 0:  # expand: the last untried move
            a = unt_s[left - 1] if pend == node else untried[node, left - 1]
            j = by_heading(node_pose, a, pm_n, pm_a)
            expanded = 1
            meta[M_XPAR] = node
            meta[M_XPOSE] = pm_p[node_pose, j]
            acts[plen - 1] = a
            cells[plen - 1] = pm_c[node_pose, j]
            node_pose = pm_p[node_pose, j]
            node_depth += 1
            node = meta[M_SIZE]
            path[plen] = node
            plen += 1
            break
        if ti[FIRST, node] < 0:
            break
        node = duct(node, ti, tf, gamma, c2, fmin, inv)
        node_pose, node_depth = ti[POSE, node], ti[DEPTH, node]
        acts[plen - 1] = ti[ACTION, node]
        cells[plen - 1] = ti[CELL, node]
        path[plen] = node
        plen += 1
    meta[M_PLEN], meta[M_PEND], meta[M_PEND_N], meta[M_EXP] = plen, pend, pend_n, expanded
    nc = plen - 1
    # ---- roll out (`DecMCTS._grow`'s second loop)
    meta[M_STAMP] += 1
    stamp = meta[M_STAMP]
    here = ti[CELL, 0]
    for i in range(nc):
        if not mark(here, stamp, ring_start, ring_len, ring_cells, near):
            meta[M_ARG0] = here
            return NEED_RING
        here = cells[i]
    prev = acts[nc - 1] if nc > 0 else -1
    pose = node_pose
    fol_node, fol_at, fol_len = -1, 0, 0
    goal = -1
    if plen > 1 and rand(st) < prm[P_FOLLOW]:
        fol_node = path[plen - 2]
        fol_at = node_depth
        fol_len = max(0, ti[SEQLEN, fol_node] - node_depth)
    if fol_len == 0 and ngoals > 0 and rand(st) < prm[P_GOAL]:
        goal = bisect_right(goal_cum, ngoals, rand(st))
    fi = 0
    unseen_from = 0  # cells[:unseen_from] have been looked from, into `seen`
    for _ in range(dmax - node_depth):
        nm = pm_n[pose]
        if nm < 0:
            meta[M_ARG0] = pose
            return NEED_MOVES
        if nm == 0:
            break
        ranked(pose, epoch, pm_n, pm_c, hcell, rk_epoch, rk)
        m = -1
        if fi < fol_len:
            m = by_heading(pose, seq[fol_node, fol_at + fi], pm_n, pm_a)
            fi += 1
            if m < 0:  # the variation ran into an obstacle: greedy from here
                fol_len = 0
                m = rk[pose, 0]
        elif goal >= 0:
            if gm_epoch[pose] != epoch:
                gm[pose, :] = -3
                gm_epoch[pose] = epoch
            m = gm[pose, goal]
            if m == -3:
                m = toward(pose, goal, pm_n, pm_p, pose_xy, goal_xy, rk, step)
                if m == -2:
                    meta[M_ARG0], meta[M_ARG1] = pose, goal
                    return NEED_GOAL
                gm[pose, goal] = m
            if m < 0:  # arrived: greedy from here
                goal = -1
        if m < 0:
            if rand(st) < eps:
                m = rk[pose, int(rand(st) * nm)]
            elif gain:  # a task-only robot: greedy on its camera's look gain
                for i in range(unseen_from, nc):  # what the path has looked from since
                    c = cells[i]
                    if lk[c, 0] < 0:
                        meta[M_ARG0] = c
                        return NEED_LOOK
                    look_see(c, stamp, lk, lj, lp, seen_at, seen)
                unseen_from = nc
                m = look_pick(pose, prev, stamp, epoch, pm_n, pm_a, pm_c, rk, hcell, near,
                              lk, lj, lp, lt, lhas, lepoch, lunseen, az, zz, cgf,
                              prm[P_GAIN_DELTA], prm[P_GAIN_POT], prm[P_MOMENTUM],
                              seen_at, seen, vals, ok)
                if m <= -2:
                    meta[M_ARG0] = -2 - m
                    return NEED_LOOK
            else:  # greedy on the potential; straight on when that is nearly as good
                m = rk[pose, 0]
                if near[pm_c[pose, m]] == stamp:
                    for r in range(1, nm):
                        k = rk[pose, r]
                        if near[pm_c[pose, k]] != stamp:
                            m = k
                            break
                if pm_a[pose, m] != prev:
                    m2 = by_heading(pose, prev, pm_n, pm_a)
                    if m2 >= 0:
                        h, h2 = hcell[pm_c[pose, m]], hcell[pm_c[pose, m2]]
                        if h2 >= h - prm[P_MOMENTUM] * abs(h) and \
                                near[pm_c[pose, m2]] != stamp:
                            m = m2
        a, c = pm_a[pose, m], pm_c[pose, m]
        pose = pm_p[pose, m]
        prev = a
        if not mark(here, stamp, ring_start, ring_len, ring_cells, near):
            meta[M_ARG0] = here
            return NEED_RING
        here = c
        acts[nc] = a
        cells[nc] = c
        nc += 1
    meta[M_NC] = nc
    if nc > 0:  # one plan per teammate (`DecMCTS._sample_combo`)
        draw_combo(st, tm_cum, tm_np, combo)
    return DONE


@numba.njit(cache=True, nogil=True)
def grow(count, resume, st, snap, ti, tf, untried, seq, meta, fm,
         top_val, top_ev, top_seq, top_len, top_n,
         pm_n, pm_a, pm_p, pm_c, pose_xy, rk_epoch, rk, gm_epoch, gm,
         hcell, goal_xy, goal_cum, ring_start, ring_len, ring_cells, near,
         tm_cum, tm_np, ds, dt, info, zw, pool, pool_key, ht,
         table, idx, lm, pv, g2l, fb, av, acc, touched, cnt, pmf, mode, delta,
         prm, dmax, path, cells, acts, unt_s, combo, gain, lk, lj, lp, lt, lhas, lepoch,
         lunseen, az, zz, cgf, seen_at, seen, vals, ok):
    """Up to `count` rollouts; returns DONE, or what is missing (meta[M_ARG0], M_ARG1),
    with meta[M_DONE] the rollouts completed. `resume`: go on with the rollout that
    stopped in scoring (its state is in meta and the scratch arrays)."""
    gamma, c2, eps, step = prm[P_GAMMA], 2.0 * prm[P_CP], prm[P_EPS], prm[P_STEP]
    epoch = meta[M_EPOCH]
    nt = len(tm_np)
    ngoals = len(goal_cum)
    done = 0
    while done < count:
        if resume:
            resume = False
            plen, nc, slot = meta[M_PLEN], meta[M_NC], meta[M_SLOT]
        else:
            status = select_and_roll(st, snap, ti, tf, untried, seq, meta, fm,
                                     pm_n, pm_a, pm_p, pm_c, pose_xy, rk_epoch, rk,
                                     gm_epoch, gm, hcell, goal_xy, goal_cum, ngoals,
                                     ring_start, ring_len, ring_cells, near,
                                     tm_cum, tm_np, nt, prm, gamma, c2, eps, step, epoch,
                                     dmax, path, cells, acts, unt_s, combo, gain, lk,
                                     lj, lp, lt, lhas, lepoch, lunseen, az, zz, cgf,
                                     seen_at, seen, vals, ok)
            if status != DONE:
                st[:] = snap
                meta[M_DONE] = done
                return status
            plen, nc, slot = meta[M_PLEN], meta[M_NC], -1
        # ---- score (a miss here resumes from this point)
        f, fm_ = 0.0, 0.0
        if nc > 0:
            if mode == EXACT:  # its fields are built by Python, into the pool
                if slot < 0:
                    slot = slot_of(combo, nt, pool_key, ht)
                    meta[M_SLOT] = slot
                    if slot < 0:
                        meta[M_DONE] = done
                        return NEED_FIELD
                f, fm_, c = score_exact(cells[:nc], table, idx, lm, pv, g2l, pool[slot],
                                        fb, av, acc, touched, cnt, pmf, delta)
            else:
                f, fm_, c = score_lazy(cells[:nc], table, idx, lm, g2l, ds, dt,
                                       combo[:nt], info, zw, fb, av, acc, touched, mode,
                                       delta)
            if c >= 0:
                meta[M_ARG0] = c
                meta[M_DONE] = done
                return NEED_FOOTPRINT
        # ---- commit the selection's writes
        pend, pend_n = meta[M_PEND], meta[M_PEND_N]
        if pend >= 0:
            for j in range(pend_n):
                untried[pend, j] = unt_s[j]
            ti[UNT, pend] = pend_n
        if meta[M_EXP]:
            par = meta[M_XPAR]
            ti[UNT, par] -= 1
            k = meta[M_SIZE]
            meta[M_SIZE] = k + 1
            ti[PARENT, k], ti[ACTION, k], ti[POSE, k] = par, acts[plen - 2], meta[M_XPOSE]
            ti[CELL, k], ti[DEPTH, k] = cells[plen - 2], ti[DEPTH, par] + 1
            ti[FIRST, k], ti[LAST, k], ti[NEXT, k] = -1, -1, -1
            ti[UNT, k], ti[TL, k], ti[PLAYS, k], ti[SEQLEN, k] = -1, ti[PLAYS, par], 0, 0
            tf[NV, k], tf[S, k], tf[BEST, k] = 0.0, 0.0, -np.inf
            if ti[LAST, par] < 0:
                ti[FIRST, par] = k
            else:
                ti[NEXT, ti[LAST, par]] = k
            ti[LAST, par] = k
            # ---- back up
        meta[M_EVALS] += 1
        if f < fm[0]:
            fm[0] = f
        if f > fm[1]:
            fm[1] = f
        tf[NV, 0] += 1.0
        tf[S, 0] += f
        improved = False
        for i in range(1, plen):
            par, k = path[i - 1], path[i]
            c = ti[PLAYS, par] + 1
            ti[PLAYS, par] = c
            d = gamma ** float(c - ti[TL, k])
            tf[NV, k] = tf[NV, k] * d + 1.0
            tf[S, k] = tf[S, k] * d + f
            ti[TL, k] = c
            if fm_ > tf[BEST, k]:  # each node lends X the best completion through it
                tf[BEST, k] = fm_
                improved = True
                for t in range(nc):
                    seq[k, t] = acts[t]
                ti[SEQLEN, k] = nc
        if improved and nc > 0:
            offer(acts, nc, fm_, meta[M_EVALS], top_val, top_ev, top_seq, top_len, top_n,
                  meta)
        done += 1
    meta[M_DONE] = done
    return DONE

