"""Signed ray counts of a closed cycle along lattice lines: the integer winding number at every grid point
(Embree), counted from the side of each point whose crossings pass no face that overlaps a coplanar face.
Used by :mod:`stages.geometry.winding_grid`."""

from __future__ import annotations

import numpy as np

from stages.geometry.raycast import grid_rays, intersector, sorted_hits
from stages.geometry.winding import PLANE_HASH, PLANE_NORMAL_QUANT
from stages.lazy import lazy

trimesh = lazy("trimesh")


#: A plane group with more faces than this is flagged whole, not paired (the bound on its pairs' work).
MAX_PLANE_GROUP = 2000
#: Face pairs tested in one vectorized batch (bounds the memory of a large mesh's candidate pairs).
PAIR_CHUNK = 1 << 20


def coplanar_overlaps(mesh: trimesh.Trimesh) -> np.ndarray:
    """Faces that overlap another coplanar face with positive area.

    A ray meets such a pair at one distance and the ray engine reports one
    of them, so a signed count through them can be off by one: a count does
    not pass a flagged face (``line_counts``). The pairs occur between parts
    and inside one part (two boxes of one mesh touching face to face). Faces
    are grouped by their plane; within a group, pairs whose bounding boxes
    overlap are tested exactly in the plane by separating axes (the six edge
    normals): triangles that only share an edge or a vertex are separated.
    A group of more than ``MAX_PLANE_GROUP`` faces is flagged whole.

    The candidate pairs of every group come at once, by sweep and prune along
    the in-plane axis of the group's largest spread (no loop over the groups:
    a marching-cubes output has thousands of small planes, and the loop cost
    2.6 s a call on a 38k-face chest); they are then filtered by the same box
    test and the same separating axes, so the flags are those of a pairwise
    test within each group.
    """
    n = mesh.face_normals
    dom = np.argmax(np.abs(n), axis=1)
    flip = np.sign(n[np.arange(len(n)), dom])
    n = n * flip[:, None]
    d = np.einsum("ij,ij->i", n, mesh.triangles[:, 0])
    scale = max(float(mesh.scale), 1e-300)
    key = np.round(n * PLANE_NORMAL_QUANT).astype(np.int64)
    # one 64-bit hash per normal (a collision only puts two normals in one group: more checks, still conservative)
    h = np.zeros(len(key), np.uint64)
    with np.errstate(over="ignore"):
        for k in range(key.shape[1]):
            h = (h ^ key[:, k].astype(np.uint64)) * np.uint64(PLANE_HASH)
    # planes: faces of one normal, chained along their offset while the gaps stay within ptol (no rounding
    # boundary splits two faces 1e-8 apart)
    tol, ptol = 1e-9 * scale, 1e-6 * scale
    order = np.lexsort((d, h))
    new_plane = np.r_[True, (np.diff(h[order]) != 0) | (np.diff(d[order]) > ptol)]
    grp = np.empty(len(n), np.int64)
    grp[order] = np.cumsum(new_plane) - 1
    cnt = np.bincount(grp)
    flagged = cnt[grp] > MAX_PLANE_GROUP
    multi = (cnt[grp] > 1) & ~flagged
    if not multi.any():
        return flagged
    tb = mesh.triangles
    bmin, bmax = tb.min(axis=1), tb.max(axis=1)
    cand = np.flatnonzero(multi)
    g = grp[cand]
    ng = int(grp.max()) + 1
    # per group: the plane's drop axis (its first face's dominant axis) and the sweep axis (the larger
    # in-plane spread of the face boxes)
    first = np.full(ng, len(n), np.int64)
    np.minimum.at(first, g, cand)
    gdom = dom[np.minimum(first, len(n) - 1)]
    lo = np.full((ng, 3), np.inf)
    hi = np.full((ng, 3), -np.inf)
    np.minimum.at(lo, g, bmin[cand])
    np.maximum.at(hi, g, bmax[cand])
    spread = hi - lo
    spread[np.arange(ng), gdom] = -1.0
    sweep = np.argmax(spread, axis=1)
    ax = sweep[g]
    s0, s1 = bmin[cand, ax], bmax[cand, ax]
    # sort by (group, box start); j after i in its group overlaps i along the sweep axis while s0[j] < s1[i] + ptol
    o = np.lexsort((s0, g))
    cand, g, s0, s1 = cand[o], g[o], s0[o], s1[o]
    # one ascending key over all groups: the group's rank times a stride past any coordinate, plus the start
    # (the key's rounding is covered by a slack; the exact box test below decides)
    base = np.minimum.reduceat(s0, np.flatnonzero(np.r_[True, np.diff(g) != 0]))
    gstart = np.r_[True, np.diff(g) != 0]
    gi = np.cumsum(gstart) - 1
    off = s0 - base[gi]
    stride = 1.5 * float(np.max(s1 - base[gi])) + 4.0 * ptol
    keyv = gi * stride + off
    slack = 4.0 * np.finfo(float).eps * (float(gi[-1]) + 1.0) * stride + ptol
    end = np.searchsorted(keyv, gi * stride + (s1 - base[gi]) + slack, side="right")
    gend = np.searchsorted(gi, gi, side="right")
    end = np.minimum(end, gend)
    reps = np.maximum(end - np.arange(len(cand)) - 1, 0)
    total = int(reps.sum())
    if total == 0:
        return flagged
    starts = np.cumsum(reps) - reps
    for a in range(0, total, PAIR_CHUNK):
        b = min(total, a + PAIR_CHUNK)
        # the pairs a..b: owner position i, partner position j = i + 1 + rank within i's run
        pos = np.arange(a, b)
        i = np.searchsorted(starts, pos, side="right") - 1
        j = i + 1 + (pos - starts[i])
        fi, fj = cand[i], cand[j]
        ov = np.all((bmin[fi] < bmax[fj] + ptol) & (bmin[fj] < bmax[fi] + ptol), axis=1)
        fi, fj = fi[ov], fj[ov]
        if not len(fi):
            continue
        keep = np.array([[x for x in range(3) if x != k] for k in range(3)])[gdom[grp[fi]]]  # (pairs, 2)
        P = np.take_along_axis(tb[fi], keep[:, None, :], axis=2)
        Q = np.take_along_axis(tb[fj], keep[:, None, :], axis=2)
        sep = np.zeros(len(fi), bool)
        for T in (P, Q):
            for e in range(3):
                ed = T[:, (e + 1) % 3] - T[:, e]
                axv = np.stack([-ed[:, 1], ed[:, 0]], axis=1)
                pp, pq = np.einsum("pkd,pd->pk", P, axv), np.einsum("pkd,pd->pk", Q, axv)
                t_ax = tol * np.linalg.norm(axv, axis=1)
                sep |= (pp.max(axis=1) <= pq.min(axis=1) + t_ax) | (pq.max(axis=1) <= pp.min(axis=1) + t_ax)
        flagged[fi[~sep]] = True
        flagged[fj[~sep]] = True
    return flagged


def line_counts(mesh: trimesh.Trimesh, ray, origins, d, span, q_line, q_t, unreliable=None, guard: float = 0.0):
    """Signed crossing counts of a closed cycle before positions ``q_t`` on lines ``origins + t d``.

    ``q_line`` (ascending) names each query's line. Returns (W int array, valid bool array): W is the
    number of entries minus exits before the position (the winding number there), counted from the
    side of the position whose crossings include no ``unreliable`` face, on lines whose crossings
    sum to zero or whose imbalance a flagged face explains (the engine reports one of two coincident
    faces: a lost crossing). With ``guard`` > 0, a position within ``guard`` of a crossing on its line
    has no valid count (the engine can lose one of two crossings closer than its step past a hit).
    """
    t, r, s, tri = sorted_hits(mesh, ray, origins, d, span, return_faces=True)
    nr = len(origins)
    per = np.bincount(r, minlength=nr)
    total = np.bincount(r, weights=s, minlength=nr)
    bad = unreliable[tri].astype(np.float64) if unreliable is not None and len(tri) else np.zeros(len(t))
    nbad = np.bincount(r, weights=bad, minlength=nr)
    pos = np.searchsorted(r * span + t, q_line * span + q_t)
    csum = np.concatenate([[0.0], np.cumsum(s)])
    bsum = np.concatenate([[0.0], np.cumsum(bad)])
    first = np.concatenate([[0], np.cumsum(per)[:-1]])[q_line]
    last = first + per[q_line]
    line_ok = ((np.abs(total) < 0.5) | (nbad > 0))[q_line]
    ok_before = line_ok & (bsum[pos] - bsum[first] < 0.5)
    ok_after = line_ok & (bsum[last] - bsum[pos] < 0.5)
    W = np.rint(np.where(ok_before, csum[pos] - csum[first], csum[pos] - csum[last])).astype(np.int64)
    valid = ok_before | ok_after
    if guard > 0:
        # the nearest crossing on the position's own line, after it and before it
        tt = np.concatenate([t, [np.inf]])
        after = np.where(pos < last, np.abs(tt[pos] - q_t), np.inf)
        before = np.where(pos > first, np.abs(q_t - tt[np.maximum(pos - 1, 0)]), np.inf)
        valid &= np.minimum(before, after) > guard
    return W, valid


#: Grid points per ``line_counts`` call (bounds the memory of a 256^3 grid).
COUNT_CHUNK = 1 << 21


def signed_counts(closed: trimesh.Trimesh, axes: list[np.ndarray], backend: str, unreliable: np.ndarray | None = None):
    """Integer winding number of a closed cycle at every grid point, per axis (``line_counts``).

    ``unreliable`` flags faces whose hits a count must not pass. Returns
    (W (3, *shape) int16, valid (3, *shape) bool).
    """
    ray, _ = intersector(closed, backend)
    shape = tuple(len(a) for a in axes)
    W = np.zeros((3, *shape), np.int16)
    valid = np.zeros((3, *shape), bool)
    lo = closed.bounds[0] - 1.0
    for k in range(3):
        i, j, origins, d = grid_rays(axes, lo, k)
        span = float(axes[k][-1] - lo[k]) + 2.0
        nk = len(axes[k])
        cnt = np.zeros(len(origins) * nk, np.int16)
        good = np.zeros(len(origins) * nk, bool)
        step = max(1, COUNT_CHUNK // nk)
        for a in range(0, len(origins), step):
            m = min(step, len(origins) - a)
            q_line = np.repeat(np.arange(m), nk)
            q_t = np.tile(axes[k] - lo[k], m)
            w, ok = line_counts(closed, ray, origins[a : a + m], d, span, q_line, q_t, unreliable)
            cnt[a * nk : (a + m) * nk] = w
            good[a * nk : (a + m) * nk] = ok
        perm = np.argsort([i, j, k])
        W[k] = np.transpose(cnt.reshape(len(axes[i]), len(axes[j]), nk), perm)
        valid[k] = np.transpose(good.reshape(len(axes[i]), len(axes[j]), nk), perm)
    return W, valid
