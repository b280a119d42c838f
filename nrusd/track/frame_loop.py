"""The frame-by-frame loop of the second round of clustering (3.4.1, Fig. 3.3; 3.4.5), compiled with numba.

Forward-differencing tracking is sequential: every frame's prediction needs
the previous frame's matches, so it cannot be vectorized across frames, and
a numpy formulation pays its per-call overhead (~60 calls, ~220 us for
three lockstep variants of 55 traces) on every frame. These loops do the
same arithmetic per trace and location, in the same order, so they give
the same labelings as that formulation (checked bit for bit on the bench
and rig scenes when they replaced it) at a fraction of the cost. The
Hungarian assignments of the ``conflicts`` and ``optimal`` rules stay with
``scipy.optimize.linear_sum_assignment``, called through ``numba.objmode``.

The conventions are those of :func:`nrusd.track.tracker.track_from_prefix`:
traces of ``V`` variants stacked side by side (trace ``v * M + j`` is trace
``j`` of variant ``v``), each variant taking a location at most once.
"""
from __future__ import annotations

import numpy as np
from numba import njit, objmode
from scipy.optimize import linear_sum_assignment

from nrusd.repair.gaps import step_from_neighbour
from nrusd.rope.structure import BELOW_PIVOT

# assignment rules, as TrackParams.assignment names them (ASSIGNMENTS order)
NEAREST, CONFLICTS, OPTIMAL = 0, 1, 2
# Beyond two frames of dead reckoning an acceleration term only amplifies the
# jitter of the last samples, so a trace in a gap extrapolates at most its velocity.
COAST_ORDER = 2


@njit(cache=True)
def keep_closest(point_index, distance):
    """Mask of candidate (trace, point) pairs that survive the conflict rule of Fig. 3.3.

    Parameters
    ----------
    point_index : (C,) int
        The location each candidate trace claims.
    distance : (C,) float
        Distance from the trace's prediction to that location, metres.

    Returns
    -------
    (C,) bool
        A location claimed by several traces stays with the closest one; the
        other traces get a gap (ties go to the earlier candidate).
    """
    n_points = 1
    for c in range(len(point_index)):
        n_points = max(n_points, point_index[c] + 1)
    best = np.full(n_points, -1, dtype=np.int64)
    for c in range(len(point_index)):
        p = point_index[c]
        if best[p] < 0 or distance[c] < distance[best[p]]:
            best[p] = c
    keep = np.zeros(len(point_index), dtype=np.bool_)
    for p in range(n_points):
        if best[p] >= 0:
            keep[best[p]] = True
    return keep


@njit(cache=True)
def _squared_distance(a, b):
    d0, d1, d2 = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True)
def _nearest_claims(locations, predicted, radius, candidates, taken):
    """Fig. 3.3 neighbourhoods: each of ``candidates`` claims its nearest free location within its radius.

    Only the locations whose x lies within a trace's radius can be within
    it, so each trace searches the slab of x-sorted locations around its
    prediction (ties go to the lower location index, as in a full scan).
    Returns (trace indices, location indices, distances) of the claims, in ``candidates`` order.
    """
    n = len(candidates)
    traces = np.empty(n, dtype=np.int64)
    points = np.empty(n, dtype=np.int64)
    distances = np.empty(n)
    by_x = np.argsort(locations[:, 0], kind="mergesort")
    sorted_locations = locations[by_x]
    sorted_x = sorted_locations[:, 0].copy()
    n_claims = 0
    for c in range(n):
        t = candidates[c]
        x, y, z = predicted[t, 0], predicted[t, 1], predicted[t, 2]
        # widened by a hair: a rounded distance may come out below its x-difference
        reach = radius[t] * (1.0 + 1e-9) + 1e-12
        best, nearest = np.inf, -1
        for k in range(np.searchsorted(sorted_x, x - reach), len(sorted_x)):
            dx = sorted_x[k] - x
            if dx > reach:
                break
            p = by_x[k]
            if taken[p]:
                continue
            dy, dz = sorted_locations[k, 1] - y, sorted_locations[k, 2] - z
            squared = dx * dx + dy * dy + dz * dz
            if squared < best or (squared == best and p < nearest):
                best, nearest = squared, p
        if nearest < 0:
            continue
        distance = np.sqrt(max(best, 0.0))
        if distance <= radius[t]:
            traces[n_claims], points[n_claims], distances[n_claims] = t, nearest, distance
            n_claims += 1
    return traces[:n_claims], points[:n_claims], distances[:n_claims]


@njit(cache=True)
def _assign_stars(cost, allowed):
    """The Hungarian assignment where every allowed pair has an end in no other allowed pair, else None.

    Then each connected group of allowed pairs is a star: one trace (or one
    location) and the locations (traces) only it may take. Since a
    disallowed pair costs more than any set of allowed ones, the optimal
    assignment holds one pair per star, its cheapest: that is the answer
    when the cheapest is unique (the usual frame); ties are left to
    :func:`_assign`.
    """
    n_rows, n_cols = cost.shape
    row_count = np.zeros(n_rows, dtype=np.int64)
    col_count = np.zeros(n_cols, dtype=np.int64)
    for r in range(n_rows):
        for c in range(n_cols):
            if allowed[r, c]:
                row_count[r] += 1
                col_count[c] += 1
    best_of_row = np.full(n_rows, -1, dtype=np.int64)  # a row's pick, as the column it takes
    for r in range(n_rows):
        for c in range(n_cols):
            if not allowed[r, c]:
                continue
            if row_count[r] > 1 and col_count[c] > 1:
                return None
            centre_is_row = row_count[r] > 1
            count = row_count[r] if centre_is_row else col_count[c]
            if count == 1:
                best_of_row[r] = c
                continue
            # the cheapest of the star's pairs wins, if nothing ties with it
            cheapest, n_cheapest, pick = np.inf, 0, -1
            for k in range(n_cols if centre_is_row else n_rows):
                if not (allowed[r, k] if centre_is_row else allowed[k, c]):
                    continue
                value = cost[r, k] if centre_is_row else cost[k, c]
                if value < cheapest:
                    cheapest, n_cheapest, pick = value, 1, k
                elif value == cheapest:
                    n_cheapest += 1
            if n_cheapest > 1:
                return None
            if centre_is_row:
                best_of_row[r] = pick
            elif pick == r:
                best_of_row[r] = c
    rows = np.nonzero(best_of_row >= 0)[0]
    return rows, best_of_row[rows]


@njit(cache=True)
def _assign(cost, allowed):
    """Hungarian assignment on ``cost`` where ``allowed``; pairs outside it cost more than any allowed set.

    Returns the (rows, cols) of the allowed pairs chosen.
    """
    stars = _assign_stars(cost, allowed)
    if stars is not None:
        return stars
    with objmode(rows="int64[:]", cols="int64[:]"):
        # a disallowed pair costs more than any set of allowed ones, so it is chosen only when forced (and then dropped)
        big = 1.0 + float(cost[allowed].sum()) if allowed.any() else 1.0
        rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
        good = allowed[rows, cols]
        rows, cols = rows[good].astype(np.int64), cols[good].astype(np.int64)
    return rows, cols


@njit(cache=True)
def _resolve_conflicts(locations, predicted, radius, traces, points, taken):
    """The ``conflicts`` rule on claims ``traces -> points``: rivals for a shared location share out the free ones.

    An extension of Fig. 3.3: the traces claiming shared locations are given
    the locations within their radii that no other trace claims (nor
    ``taken``) by a minimum-total-distance (Hungarian) assignment among
    themselves only. Returns the (trace indices, location indices) that stand.
    """
    n_locations = len(locations)
    claims = np.zeros(n_locations, dtype=np.int64)
    for c in range(len(points)):
        claims[points[c]] += 1
    alone = taken.copy()
    n_shared = 0
    for c in range(len(points)):
        if claims[points[c]] > 1:
            n_shared += 1
        else:
            alone[points[c]] = True
    if n_shared == 0:
        return traces, points
    rivals = np.empty(n_shared, dtype=np.int64)
    out_traces = np.empty(len(points), dtype=np.int64)
    out_points = np.empty(len(points), dtype=np.int64)
    n_out = r = 0
    for c in range(len(points)):
        if claims[points[c]] > 1:
            rivals[r] = traces[c]
            r += 1
        else:
            out_traces[n_out], out_points[n_out] = traces[c], points[c]
            n_out += 1
    cost = np.empty((n_shared, n_locations))
    allowed = np.empty((n_shared, n_locations), dtype=np.bool_)
    for r in range(n_shared):
        t = rivals[r]
        for p in range(n_locations):
            cost[r, p] = np.sqrt(_squared_distance(locations[p], predicted[t]))
            allowed[r, p] = cost[r, p] <= radius[t] and not alone[p]
    rows, cols = _assign(cost, allowed)
    for k in range(len(rows)):
        out_traces[n_out], out_points[n_out] = rivals[rows[k]], cols[k]
        n_out += 1
    return out_traces[:n_out], out_points[:n_out]


@njit(cache=True)
def _match_optimal(locations, predicted, radius, candidates, taken):
    """Minimum-total-distance one-to-one assignment of ``candidates`` within the same neighbourhoods (Hungarian)."""
    n_locations = len(locations)
    cost = np.empty((len(candidates), n_locations))
    allowed = np.empty((len(candidates), n_locations), dtype=np.bool_)
    for c in range(len(candidates)):
        t = candidates[c]
        for p in range(n_locations):
            cost[c, p] = np.sqrt(_squared_distance(predicted[t], locations[p]))
            allowed[c, p] = cost[c, p] <= radius[t] and not taken[p]
    rows, cols = _assign(cost, allowed)
    return candidates[rows], cols


@njit(cache=True)
def _match_one(rule, locations, predicted, radius, candidates, taken):
    """The ``candidates``' matches by one variant's assignment ``rule``, skipping ``taken`` locations."""
    if rule == OPTIMAL:
        return _match_optimal(locations, predicted, radius, candidates, taken)
    traces, points, distances = _nearest_claims(locations, predicted, radius, candidates, taken)
    if rule == CONFLICTS:
        return _resolve_conflicts(locations, predicted, radius, traces, points, taken)
    keep = keep_closest(points, distances)
    return traces[keep], points[keep]


@njit(cache=True)
def _match_variants(locations, predicted, radius, rules, n_traces, point_of):
    """Fig. 3.3 for every variant's stacked traces at once; writes each trace's location into ``point_of``.

    One nearest-location search serves the variants that use it; where two
    traces of a variant claim one location, that variant's rule settles it.
    """
    n_locations = len(locations)
    no_taken = np.zeros(n_locations, dtype=np.bool_)
    everyone = np.arange(len(predicted))
    traces, points, distances = _nearest_claims(locations, predicted, radius, everyone, no_taken)
    n_variants = len(rules)
    key = (traces // n_traces) * n_locations + points
    claims = np.zeros(n_variants * n_locations, dtype=np.int64)
    for c in range(len(key)):
        claims[key[c]] += 1
    has_shared = np.zeros(n_variants, dtype=np.bool_)
    for c in range(len(key)):
        if claims[key[c]] > 1:
            has_shared[traces[c] // n_traces] = True
    for v in range(n_variants):
        if rules[v] == OPTIMAL:
            chosen, at = _match_optimal(locations, predicted, radius, everyone[v * n_traces:(v + 1) * n_traces],
                                        no_taken)
            point_of[chosen] = at
        elif rules[v] == CONFLICTS and has_shared[v]:
            mine = (traces // n_traces) == v
            chosen, at = _resolve_conflicts(locations, predicted, radius, traces[mine], points[mine], no_taken)
            point_of[chosen] = at
    # the nearest rule of Fig. 3.3, for every other variant at once: of the traces sharing a location, the closest keeps it
    by_nearest = np.empty(len(key), dtype=np.bool_)
    for c in range(len(key)):
        rule = rules[traces[c] // n_traces]
        by_nearest[c] = rule == NEAREST or (rule == CONFLICTS and not has_shared[traces[c] // n_traces])
    keep = keep_closest(key[by_nearest], distances[by_nearest])
    point_of[traces[by_nearest][keep]] = points[by_nearest][keep]


@njit(cache=True)
def _drop_stretched(point_of, locations, predicted, pairs, limits, use_only, only):
    """Undo assignments that would stretch a rope segment (eq. 3.4), in place.

    Of the two ends of a stretched segment, the one farther from its
    prediction loses its location (it is the likelier wrong match); with
    ``use_only``, just the traces ``only (N,)`` marks may lose theirs (the
    other end was accepted before). ``limits`` are squared lengths.
    """
    suspects = np.zeros(len(point_of), dtype=np.bool_)
    for e in range(len(pairs)):
        a, b = pairs[e, 0], pairs[e, 1]
        if point_of[a] < 0 or point_of[b] < 0:
            continue
        pa, pb = locations[point_of[a]], locations[point_of[b]]
        if not _squared_distance(pa, pb) > limits[e]:
            continue
        if use_only:
            suspects[a if only[a] else b] = True
        else:
            suspects[a if _squared_distance(pa, predicted[a]) >= _squared_distance(pb, predicted[b]) else b] = True
    for t in range(len(point_of)):
        if suspects[t]:
            point_of[t] = -1


@njit(cache=True)
def _exchange_folded(point_of, locations, predicted, pairs, limits, segments_of):
    """Exchange the locations of two rope neighbours where that unstretches a segment (eq. 3.4), in place.

    Where a rope folds, a marker passes its neighbour and the two traces
    swap (3.4.2); the swap shows only later, when the rope straightens and
    the outer segment stretches. Of a stretched segment's two ends, the one
    farther from its prediction (the suspect) trades locations with its
    neighbour on the other side when that leaves the suspect's segment and
    the neighbour's outer segment within their limits, else the other end
    does so (a rope's last two markers folded onto each other, then the
    segment above them stretched: the end's inner neighbour, not the marker
    above, was off; dangling-ropes with one rope, seed 3); otherwise
    :func:`_drop_stretched` refuses the match. ``segments_of (N, 2)`` are the
    segments (rows of ``pairs``) at each trace, -1 where none. Returns the
    exchanged pairs of traces, (K, 2).
    """
    exchanged = np.empty((len(pairs), 2), dtype=np.int64)
    n_exchanged = 0
    for e in range(len(pairs)):
        a, b = pairs[e, 0], pairs[e, 1]
        if point_of[a] < 0 or point_of[b] < 0:
            continue
        if not _squared_distance(locations[point_of[a]], locations[point_of[b]]) > limits[e]:
            continue
        miss_a = _squared_distance(locations[point_of[a]], predicted[a])
        miss_b = _squared_distance(locations[point_of[b]], predicted[b])
        first, second = (a, b) if miss_a >= miss_b else (b, a)
        for suspect, kept in ((first, second), (second, first)):
            other = _exchange_with_next(point_of, locations, pairs, limits, segments_of, e, suspect, kept)
            if other >= 0:
                exchanged[n_exchanged] = suspect, other
                n_exchanged += 1
                break
    return exchanged[:n_exchanged]


@njit(cache=True)
def _exchange_with_next(point_of, locations, pairs, limits, segments_of, e, suspect, kept):
    """Trade the locations of ``suspect`` and its neighbour beyond stretched segment ``e`` (to ``kept``) if that
    leaves both within their limits; the neighbour traded with, -1 for none."""
    for f in segments_of[suspect]:
        if f < 0 or f == e:
            continue
        other = pairs[f, 0] if pairs[f, 1] == suspect else pairs[f, 1]
        if point_of[other] < 0 or _squared_distance(locations[point_of[kept]], locations[point_of[other]]) > limits[e]:
            continue
        fits = True
        for g in segments_of[other]:
            if g < 0 or g == f:
                continue
            beyond = pairs[g, 0] if pairs[g, 1] == other else pairs[g, 1]
            if point_of[beyond] >= 0 and _squared_distance(locations[point_of[suspect]],
                                                           locations[point_of[beyond]]) > limits[g]:
                fits = False
        if fits:
            point_of[suspect], point_of[other] = point_of[other], point_of[suspect]
            return other
    return -1


@njit(cache=True)
def _backdate_exchange(i, a, b, source, positions, history, n_history, residual, lookback, closest):
    """Move an exchange of traces ``a`` and ``b`` at frame ``i`` back to where their labels crossed, in place.

    A fold shows as a stretched segment only some frames after the two
    markers passed each other (3.4.2). Over the last ``lookback`` frames in
    which both traces were found, the crossing is the frame after the two
    came closest (as :func:`nrusd.repair.swaps._crossing_frame` takes it), if
    they came closer than ``closest`` metres; ``source`` from there to frame
    ``i - 1`` and the prediction state of those frames are exchanged too.
    """
    best, nearest = closest * closest, -1
    j = i - 1
    while j >= max(i - lookback, 0) and source[j, a] >= 0 and source[j, b] >= 0:
        squared = _squared_distance(positions[source[j, a]], positions[source[j, b]])
        if squared < best:
            best, nearest = squared, j
        j -= 1
    if nearest < 0:
        return
    for j in range(nearest + 1, i):
        source[j, a], source[j, b] = source[j, b], source[j, a]
    for w in range(min(i - 1 - nearest, history.shape[0])):
        for k in range(3):
            history[w, a, k], history[w, b, k] = history[w, b, k], history[w, a, k]
    n_history[a], n_history[b] = n_history[b], n_history[a]
    for s in range(residual.shape[0]):
        residual[s, a], residual[s, b] = residual[s, b], residual[s, a]


@njit(cache=True)
def _drop_off_pivot(point_of, locations, pivots, tolerance, refused, patience, holder):
    """Refuse, in place, a rope end's location off the sphere about the fixed point it hangs from.

    ``pivots (N, 4)``: each trace's fixed point (centre, radius; NaN radius
    for none, :func:`nrusd.rope.structure.hanging_point`). The end is a
    segment from that point, so like a rope segment (eq. 3.4) it neither
    stretches nor shrinks beyond ``tolerance`` of its radius; a run of a
    rope's traces that slid one marker along it keeps every segment's length
    but puts the end a segment off its sphere. ``refused (N,)`` counts each
    end's refusals in a row: beyond ``patience`` the point no longer holds
    (the bar was moved) and its radius becomes -inf, for good. An end with a
    ``holder (N,)`` (:func:`_follow_holders`) is not refused: the holder is a
    marker beside the joint the end swings about, and until the nearest one
    has shown its grip a farther one holds it, whose distance strays (jump
    rope seed 3: rope recall of the tracker 0.36 refusing, 0.50 not).
    """
    for t in range(len(point_of)):
        radius = pivots[t, 3]
        if point_of[t] < 0 or not np.isfinite(radius) or holder[t] >= 0:
            continue
        distance = np.sqrt(_squared_distance(locations[point_of[t]], pivots[t, :3]))
        if abs(distance - radius) <= tolerance * radius:
            refused[t] = 0
            continue
        refused[t] += 1
        if refused[t] > patience:
            pivots[t, 3] = -np.inf
        else:
            point_of[t] = -1


@njit(cache=True)
def _follow_holders(pivots, holder, held_radius, point_of, is_lost, locations):
    """Centre, in place, each held rope end's sphere in ``pivots (N, 4)`` on where its holder is found in this frame.

    ``holder (N,)`` is the trace holding each end (a hand's; -1 for none,
    :func:`nrusd.rope.structure.held_point`) and ``held_radius (N,)`` the
    end's distance from it. While the holder is unseen, or found again after
    a gap beyond coasting (``is_lost (N,)``: its body links are yet to
    confirm it), the end has no point (NaN radius; jump rope seed 4: an end
    lost with its hand marker's trace took the hand marker's location).
    """
    for t in range(len(holder)):
        h = holder[t]
        if h < 0:
            continue
        if point_of[h] >= 0 and not is_lost[h]:
            pivots[t, :3] = locations[point_of[h]]
            pivots[t, 3] = held_radius[t]
        else:
            pivots[t, 3] = np.nan


@njit(cache=True)
def _taken_in_block(point_of, v, n_traces, n_locations):
    """(n_locations,) bool: the frame's locations taken by labeling ``v``'s block of ``n_traces`` in ``point_of``."""
    taken = np.zeros(n_locations, dtype=np.bool_)
    for t in range(v * n_traces, (v + 1) * n_traces):
        if point_of[t] >= 0:
            taken[point_of[t]] = True
    return taken


@njit(cache=True)
def _find_lost_ends(point_of, locations, pivots, lost, held, tolerance, predicted, n_variants, n_traces):
    """Find, in place, a lost rope end that hangs from a fixed point, or is held, anywhere on its sphere.

    A rope lost from its end down (``lost (N,)``: the end and its neighbour
    in a gap beyond coasting) has no found marker to be found again beside,
    and its prediction has stopped where it was last seen while the rope
    swings on. Its end is on the sphere about its fixed point (``pivots (N,
    4)``, within ``tolerance`` of the radius) and, unless ``held (N,)`` by
    a marker that moves it anywhere, :data:`BELOW_PIVOT` radii below it: the
    free location there nearest the prediction is taken, in each of the
    ``n_variants`` labelings' blocks of ``n_traces``.
    """
    for v in range(n_variants):
        taken = _taken_in_block(point_of, v, n_traces, len(locations))
        for t in range(v * n_traces, (v + 1) * n_traces):
            if not lost[t] or not np.isfinite(pivots[t, 3]):
                continue
            radius, best, nearest = pivots[t, 3], -1, np.inf
            for p in range(len(locations)):
                if taken[p] or (not held[t] and locations[p, 1] > pivots[t, 1] - BELOW_PIVOT * radius):
                    continue
                distance = np.sqrt(_squared_distance(locations[p], pivots[t, :3]))
                if abs(distance - radius) <= tolerance * radius:
                    squared = _squared_distance(locations[p], predicted[t])
                    if squared < nearest:
                        best, nearest = p, squared
            if best >= 0:
                point_of[t], taken[best] = best, True


@njit(cache=True)
def _drop_unanchored(point_of, is_lost, pairs, anchors_needed, locations, body_links, body_limits, pivots):
    """A trace in a gap for long (``is_lost``) may only take a location next to found rope neighbours, in place.

    Its prediction has drifted, so a location near it is as likely another
    lost marker; found neighbours (checked by the stretch gate) anchor it,
    at least one and ``anchors_needed (N,)`` of them; the fixed point a rope
    end hangs from (``pivots (N, 4)``, checked by :func:`_drop_off_pivot`)
    is one of them. A trace on no rope is
    anchored by its ``body_links (K, 2)`` whose squared lengths lie within
    ``body_limits (K, 2)`` (low, high). Beyond 3.4.3's small
    gaps (``TrackParams.anchor_after_frames``): on the real ropes a trace 6
    frames into a gap beside two missing neighbours took the next marker
    along (DLO1/61 seed 2 98.95 %, 100 % with the anchor; dangling-ropes
    seeds 1-12 unchanged, seed 14 98.7 -> 97.2 %). Actor traces found again
    next to one found body link fell to 97.8 % accuracy on jump rope seed 11;
    with both links 99.57 % or better on seeds 1-12. Two lost neighbours found
    in the same frame anchor each other, but one dropped for want of its
    other anchor no longer anchors the first (the ribbon's end, seed 1).
    """
    dropped = True
    while dropped:  # a lost trace dropped here anchors no one: until none is dropped
        dropped = False
        anchors = np.where(np.isfinite(pivots[:, 3]), 1, 0)
        for e in range(len(pairs)):
            a, b = pairs[e, 0], pairs[e, 1]
            if point_of[b] >= 0:
                anchors[a] += 1
            if point_of[a] >= 0:
                anchors[b] += 1
        for e in range(len(body_links)):
            a, b = body_links[e, 0], body_links[e, 1]
            if point_of[a] < 0 or point_of[b] < 0:
                continue
            squared = _squared_distance(locations[point_of[a]], locations[point_of[b]])
            if body_limits[e, 0] <= squared <= body_limits[e, 1]:
                anchors[a] += 1
                anchors[b] += 1
        for t in range(len(point_of)):
            if is_lost[t] and point_of[t] >= 0 and anchors[t] < max(anchors_needed[t], 1):
                point_of[t] = -1
                dropped = True


@njit(cache=True)
def _predict(history, n_history, gap_length, order_of, table, max_coast_frames, residual, adaptive, candidates,
             predicted):
    """Eq. 3.1-3.2 for every trace into ``predicted (N, 3)``; with ``adaptive`` every order into ``candidates``.

    A trace in a gap coasts at most at order :data:`COAST_ORDER`, and holds
    still (order 1) after ``max_coast_frames``. With ``adaptive`` (an
    extension of 3.4.1, where one order serves the whole session) each
    trace uses the eligible order whose running mean squared miss
    (``residual (S, N)``) is smallest, ties going to the higher order: every
    order predicts alike for a still marker, and at the onset of motion the
    higher order follows it sooner.
    """
    n_orders = history.shape[0]
    for t in range(history.shape[1]):
        limit = min(n_history[t], order_of[t] if not adaptive else n_orders)
        if gap_length[t] > 0:
            limit = min(limit, COAST_ORDER)
        if gap_length[t] > max_coast_frames:
            limit = 1
        order = limit
        if adaptive:
            best = np.inf
            for s in range(n_orders, 0, -1):
                for k in range(3):
                    value = 0.0
                    for w in range(n_orders):
                        value += table[s, w] * history[w, t, k]
                    candidates[s - 1, t, k] = value
                if s <= limit and residual[s - 1, t] < best:
                    best, order = residual[s - 1, t], s
        for k in range(3):
            value = 0.0
            for w in range(n_orders):
                value += table[order, w] * history[w, t, k]
            predicted[t, k] = value


@njit(cache=True)
def _update_residuals(residual, candidates, current, matched, gap_length, n_history, decay):
    """Fold this frame's miss of every order's prediction into ``residual (S, N)``, in place.

    Only traces found in this frame and the previous one count: across a gap
    the history holds predictions, and their miss says nothing about the order.
    """
    for t in range(len(matched)):
        if not matched[t] or gap_length[t] != 0:
            continue
        for s in range(1, len(residual) + 1):
            if s <= n_history[t]:
                miss = _squared_distance(candidates[s - 1, t], current[t])
                residual[s - 1, t] = (1 - decay) * residual[s - 1, t] + decay * miss


@njit(cache=True)
def _structural_estimate(t, located, found, neighbours, beyond, chords, seen, pivots, alpha, beta, out):
    """The ``N`` of eq. 3.10 for trace ``t`` into ``out (3,)``: where its rope's shape puts it (eq. 3.5-3.8).

    Eq. 3.8 steps from a neighbour ``m_j`` known over the gap ("complete
    over the same span", 3.4.3); here that is a rope neighbour ``found
    (N,)`` in this frame, the one towards the anchored end first, at its
    location in ``located (N, 3)``. With neither found, ``N`` is unknown
    and the trace goes on by ``V``: a neighbour's own estimate would carry
    its error on to the next marker, and a lost end would step from it onto
    its lost neighbour's marker. The step is the segment's chord when both
    markers were last found (``chords (N, 2)``, eq. 3.5 with its one known
    end). Eq. 3.6's preliminary ``m~_i`` is ``i``'s own prediction,
    which in a gap is the last frame's ``F`` and moves with the rope, where
    its last sighting (``seen (N, 3)``) lags the rope by the whole gap; only
    a rope's anchored end, a segment from a bar, hook or hand, keeps to its
    last sighting. Eq. 3.7's second direction runs between two found
    markers: from ``j`` across to the marker on ``i``'s other side or,
    failing that, along the rope from the marker beyond ``j`` to ``j``, or
    from the fixed point a rope end ``j`` hangs from or is held by (``pivots (N, 4)``).
    NaN where unknown.
    """
    side = 0 if neighbours[t, 0] >= 0 and found[neighbours[t, 0]] else 1  # towards the anchored end first
    j, other = neighbours[t, side], neighbours[t, 1 - side]
    if j < 0 or not found[j]:
        out[:] = np.nan
        return
    further = beyond[t, side]
    across = np.full(3, np.nan)
    if other >= 0 and found[other]:
        across[:] = located[other] - located[j]
    elif further >= 0 and found[further]:
        across[:] = located[j] - located[further]
    elif further < 0 and np.isfinite(pivots[j, 3]):
        across[:] = located[j] - pivots[j, :3]
    preliminary = seen[t] if neighbours[t, 0] < 0 else located[t]
    step_from_neighbour(located[j], preliminary, chords[t, side], across, True, alpha, beta, out)


@njit(cache=True)
def track_frames(start, stop, positions, offsets, history, n_history, gap_length, n_temporary, residual, adaptive,
                 order_of, table, rules, n_traces, search_radius, radius_growth, max_coast_frames, anchor_after_frames,
                 fold_lookback, decay,
                 pairs, limits, segments_of, anchors_needed, body_links, body_limits, pivots, pivot_tolerance, refused,
                 holder, held_radius, bridge_after, emit, neighbours, beyond, chords, seen, alpha, beta,
                 source, temporary_positions, is_temporary):
    """Label frames ``start..stop-1``, carrying the per-trace state (updated in place) from frame to frame.

    State, all stacked over the ``N`` traces of every variant: ``history (S,
    N, 3)`` (``history[w - 1]`` = location ``w`` frames ago, measured or
    predicted in a gap), ``n_history`` rows that hold a location,
    ``gap_length`` frames since the last match, ``n_temporary`` consecutive
    temporary markers (3.4.5), ``residual (S, N)`` for the adaptive order,
    ``chords (N, 2)`` each rope trace's segments to its ``neighbours (N,
    2)`` when last found whole and ``seen (N, 3)`` where it was last found
    (eq. 3.5's ``k``). ``radius_growth`` is metres per frame in
    a gap. A rope trace in a gap for more than ``anchor_after_frames`` is
    found again only next to found rope neighbours, a trace on no rope after
    ``max_coast_frames`` only where its body links hold. Two rope neighbours
    exchanged where a fold stretched the rope are exchanged back to where
    they came closest within ``fold_lookback`` frames. ``pairs (E, 2)``/``limits (E,)`` are the
    rope segments and their squared eq. 3.4 limits (E = 0: no gate),
    ``anchors_needed (N,)`` the found neighbours a lost trace needs,
    ``body_links (K, 2)``/``body_limits (K, 2)`` the anchors of traces on no
    rope and their squared (low, high) lengths, ``pivots (N, 4)`` the fixed
    points rope ends hang from (:func:`_drop_off_pivot`, within ``pivot_tolerance``,
    given up after ``max_coast_frames`` refusals in a row, counted in ``refused (N,)``), there held ends'
    points found in every frame at their ``holder (N,)``, ``held_radius (N,)`` from it (:func:`_follow_holders`);
    ``bridge_after (N,)`` the frames into a gap from which eq. 3.10 steers each trace (-1 never),
    ``beyond (N, 2)`` the marker past each neighbour (:func:`_structural_estimate`).
    Writes ``source[i]`` and, with ``emit``, ``temporary_positions[i]`` and ``is_temporary[i]``.
    """
    n_all = history.shape[1]
    n_orders = history.shape[0]
    predicted = np.empty((n_all, 3))
    candidates = np.empty((n_orders, n_all, 3))
    radius = np.empty(n_all)
    current = np.empty((n_all, 3))
    structural = np.empty(3)
    is_lost = np.empty(n_all, dtype=np.bool_)
    ends_lost = np.zeros(n_all, dtype=np.bool_)
    no_one = np.zeros(n_all, dtype=np.bool_)
    gate = len(pairs) > 0
    for i in range(start, stop):
        lo, hi = offsets[i], offsets[i + 1]
        locations = positions[lo:hi]
        _predict(history, n_history, gap_length, order_of, table, max_coast_frames, residual, adaptive, candidates,
                 predicted)
        # the prediction drifts while a trace coasts through a gap: its neighbourhood grows
        for t in range(n_all):
            radius[t] = search_radius + radius_growth * min(gap_length[t], max_coast_frames)
            # a rope trace beyond the small gaps needs an anchor; one on no rope (an actor's) has none to find
            is_lost[t] = gap_length[t] > (anchor_after_frames if segments_of[t, 0] >= 0 else max_coast_frames)
        point_of = np.full(n_all, -1, dtype=np.int64)
        if hi > lo:
            _match_variants(locations, predicted, radius, rules, n_traces, point_of)
        _follow_holders(pivots, holder, held_radius, point_of, is_lost, locations)
        if hi > lo and gate:
            for a, b in _exchange_folded(point_of, locations, predicted, pairs, limits, segments_of):
                _backdate_exchange(i, a, b, source, positions, history, n_history, residual, fold_lookback,
                                   search_radius)
            _drop_stretched(point_of, locations, predicted, pairs, limits, False, no_one)
            _drop_off_pivot(point_of, locations, pivots, pivot_tolerance, refused, max_coast_frames, holder)
            _drop_unanchored(point_of, is_lost, pairs, anchors_needed, locations, body_links, body_limits, pivots)
        matched = point_of >= 0
        for t in range(n_all):
            if matched[t]:
                current[t] = locations[point_of[t]]
            else:
                current[t] = np.nan
        next_history = predicted.copy()
        need = (bridge_after >= 0) & (gap_length >= bridge_after) & ~matched
        retry = np.zeros(n_all, dtype=np.bool_)
        located = np.empty((0, 3))  # this frame's locations where found, the predictions elsewhere
        for t in range(n_all):
            if not need[t]:
                continue
            n_temporary[t] += 1
            # eq. 3.10 with alpha = 1 / (consecutive temporaries) is F = V on a gap's first frame,
            # which already found nothing; blend, and search again, from the second frame on
            if n_temporary[t] <= 1:
                continue
            if not len(located):
                located = np.where(np.expand_dims(matched, 1), current, predicted)
            weight = 1.0 / n_temporary[t]
            _structural_estimate(t, located, matched, neighbours, beyond, chords, seen, pivots, alpha, beta,
                                 structural)
            for k in range(3):
                if np.isfinite(structural[k]):
                    next_history[t, k] = weight * predicted[t, k] + (1 - weight) * structural[k]
            # a blend close to V would only repeat the search that failed
            quarter = 0.25 * radius[t]
            retry[t] = _squared_distance(next_history[t], predicted[t]) > quarter * quarter
        if hi > lo and retry.any():
            found_by = np.zeros(n_all, dtype=np.bool_)
            for v in range(len(rules)):
                block = slice(v * n_traces, (v + 1) * n_traces)
                wanted = np.nonzero(retry[block])[0] + v * n_traces
                if not len(wanted):
                    continue
                taken = _taken_in_block(point_of, v, n_traces, hi - lo)
                chosen, at = _match_one(rules[v], locations, next_history, radius, wanted, taken)
                point_of[chosen] = at
                found_by[chosen] = True
            if gate:
                _drop_stretched(point_of, locations, next_history, pairs, limits, True, found_by)
                _drop_off_pivot(point_of, locations, pivots, pivot_tolerance, refused, max_coast_frames, holder)
                _drop_unanchored(point_of, is_lost, pairs, anchors_needed, locations, body_links, body_limits, pivots)
            for t in range(n_all):
                if retry[t] and point_of[t] >= 0:
                    matched[t] = True
                    current[t] = locations[point_of[t]]
        if hi > lo and gate:
            # a rope lost from its end on: its end is found again on the sphere about its fixed point or holder
            for t in range(n_all):
                inward = neighbours[t, 1] if neighbours[t, 0] < 0 else (neighbours[t, 0] if neighbours[t, 1] < 0 else -1)
                ends_lost[t] = (not matched[t] and inward >= 0 and not matched[inward]
                                and gap_length[t] > max_coast_frames and gap_length[inward] > max_coast_frames)
            if ends_lost.any():
                _find_lost_ends(point_of, locations, pivots, ends_lost, holder >= 0, pivot_tolerance, next_history,
                                len(rules), n_traces)
                for t in range(n_all):
                    if ends_lost[t] and point_of[t] >= 0:
                        matched[t] = True
                        current[t] = locations[point_of[t]]
        if emit:
            for t in range(n_all):
                if need[t] and not matched[t]:
                    temporary_positions[i, t] = next_history[t]
                    is_temporary[i, t] = True
        # remember where each found marker was and the chords of its segments found whole (the k of eq. 3.5)
        for t in range(n_all):
            if matched[t]:
                seen[t] = current[t]
                for s in range(2):
                    if neighbours[t, s] >= 0 and matched[neighbours[t, s]]:
                        chords[t, s] = np.sqrt(_squared_distance(current[t], current[neighbours[t, s]]))
            source[i, t] = lo + point_of[t] if matched[t] else -1
        if adaptive:
            _update_residuals(residual, candidates, current, matched, gap_length, n_history, decay)
        for w in range(n_orders - 1, 0, -1):
            history[w] = history[w - 1]
        for t in range(n_all):
            history[0, t] = current[t] if matched[t] else next_history[t]
            # a trace found again after a gap restarts its differences: the predicted samples
            # in its history would give it a false velocity
            if matched[t]:
                n_temporary[t] = 0
                n_history[t] = 1 if gap_length[t] > 0 else min(n_history[t] + 1, order_of[t])
                gap_length[t] = 0
            else:
                n_history[t] = min(n_history[t] + 1, order_of[t])
                gap_length[t] += 1
