"""Plain numpy reference of PCLG labeling: one frame at a time, Python loops.

The same algorithm as :func:`dlojax.labeling.label` (same field, tangents, beam, skips,
stops, first-step re-scoring, tie-break, orientation and the last skip judged again),
written independently of JAX with loops over frames, starts, steps and beam entries
(numpy only over the candidates of one entry). The tests use it as an independent
check; the benchmark as the speed baseline. Float64 throughout.
"""

from __future__ import annotations

import math

import numpy as np

from dlojax.spec import DLOSpec, FrameStatus, Labeling

__all__ = ["chain_score", "field_values", "in_doubt", "label_reference"]

FIRST_STEPS = 2  # see dlojax.labeling.FIRST_STEPS
EARLY_STARTS = 2  # see dlojax.labeling.EARLY_STARTS
END_NEIGHBOURS = 10  # see dlojax.labeling.END_NEIGHBOURS
ISOLATED = 0.0  # see dlojax.labeling.starts.ISOLATED
MERGE_OCCLUSIONS = 1.5  # see dlojax.field.MERGE_OCCLUSIONS
DEFAULT_TANGENT = "either"  # see dlojax.labeling.DEFAULT_TANGENT
TURN_DOUBT = 1.0  # see dlojax.labeling.TURN_DOUBT


def field_values(params):
    """The field's parameters (:class:`dlojax.field.FieldParams`) as the plain floats the
    reference computes with: covariance entries, log-determinant, slack, penalties,
    bending weight, tail variance and weight, kink factor, the turn prior's concentration
    and flat weight."""
    c = np.asarray(params.sigma_chol, float)
    l11, l21, l22 = math.exp(c[0]), float(c[1]), math.exp(c[2])
    return dict(
        s11=l11 * l11, s12=l11 * l21, s22=l21 * l21 + l22 * l22,
        logdet=2.0 * (c[0] + c[2]),
        slack=math.exp(float(params.log_slack)),
        occ=math.exp(float(params.log_occlusion)),
        out=math.exp(float(params.log_outlier)),
        bend=math.exp(float(params.log_bend)),
        tau2=math.exp(2.0 * float(params.log_tail)),
        w=1.0 / (1.0 + math.exp(-float(params.tail_logit))),
        kink=math.exp(float(params.log_kink)),
        kappa=math.exp(-2.0 * float(params.log_turn)),
        floor=1.0 / (1.0 + math.exp(-float(params.turn_logit))),
    )


def _sinc(t):
    t = np.asarray(t, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.sin(t) / np.where(np.abs(t) < 1e-4, 1.0, t)
    return np.where(np.abs(t) < 1e-4, 1.0 - t * t / 6.0 + t**4 / 120.0, v)


def _dsinc(t):
    t = np.asarray(t, float)
    tt = np.where(np.abs(t) < 1e-3, 1.0, t)
    return np.where(np.abs(t) < 1e-3, -t / 3.0, (tt * np.cos(tt) - np.sin(tt)) / (tt * tt))


def _div(a, b):
    b = np.asarray(b, float)
    ok = np.abs(b) > 1e-12
    return np.where(ok, a / np.where(ok, b, 1.0), 0.0)


def _acos(c):
    return np.arccos(np.clip(c, -1.0 + 1e-7, 1.0 - 1e-7))


def _inv_sinc(x):
    x = np.clip(np.asarray(x, float), 0.0, 1.0)
    th = np.minimum(np.sqrt(6.0 * (1.0 - x) + 1e-12), math.pi)
    th = np.where(x < 0.5, math.pi * (1.0 - x) ** 0.72, th)
    for _ in range(4):
        d = _dsinc(th)
        th = th - _div(_sinc(th) - x, np.where(np.abs(d) > 1e-6, d, -1e-6))
        th = np.clip(th, 0.0, math.pi)
    return th


def _mixture(e, var, k, p):
    """The residual's log-density, core and tail (dlojax.field.residual_log_density)."""
    vt = var + k * p["tau2"]
    core = math.log(1.0 - p["w"]) - 0.5 * e * e / var
    tail = math.log(p["w"]) + 0.5 * np.log(var / vt) - 0.5 * e * e / vt
    return np.logaddexp(core, tail)


def _ll(r, theta, k, p):
    ds = _dsinc(theta)
    var = k * (p["s11"] - 2.0 * p["s12"] * ds + p["s22"] * ds * ds)
    e = r - _sinc(theta)
    return _mixture(e, var, k, p) - math.log(2.0 * math.pi) - 0.5 * (p["logdet"] + 2.0 * np.log(k))


def _ll_free(r, k, p):
    """:func:`_ll` at the angle that puts ``r`` on the locus (a step with no tangent):
    within reach the residual is 0, beyond it r - 1 at theta = 0, where n^T Sigma n is
    Sigma_11 (dlojax.field.free_angle_log_likelihood)."""
    e = np.maximum(r - 1.0, 0.0)
    return (_mixture(e, k * p["s11"], k, p) - math.log(2.0 * math.pi)
            - 0.5 * (p["logdet"] + 2.0 * np.log(k)))


def _norm(v):
    return np.sqrt(np.sum(v * v, axis=-1))


def _unit(v):
    n = _norm(v)
    return v / n if n > 1e-12 else np.zeros_like(v)


def _reflect(t, u):
    return 2.0 * np.dot(t, u) * u - t


def _circle_tangent(a, b, c):
    e1, e2 = b - a, c - b
    n1, n2 = _norm(e1), _norm(e2)
    u1, u2 = _unit(e1), _unit(e2)
    m = _unit(n2 * u1 + n1 * u2)
    return _unit(_reflect(m, u2))


def _gain(rho, theta, mask, slot, arcl, p, max_skip, back=0.0, merge=None):
    """Candidate gains and skips (see dlojax.field.candidate_gain); with ``merge`` (a
    mask), also each candidate read as a line-of-sight merge of slots (k, k + 1) where
    that is better (see dlojax.field.fast_gain): then (gain, k, theta, merged)."""
    n = arcl.shape[0]
    s0 = arcl[min(max(slot, 0), n - 1)]
    kmax = min(max(n - 1 - slot, 1), max_skip)
    # arc lengths of steps of 1..kmax slots; the step is the one whose arc length is
    # nearest the arc the candidate asks for (first step: the shortest that reaches it)
    arc_k = arcl[slot + 1:slot + kmax + 1] - s0
    if theta is None:
        want, thr = rho / (1.0 + p["slack"]), arc_k[:-1]
    else:
        want, thr = _div(rho, _sinc(theta)) - back, 0.5 * (arc_k[:-1] + arc_k[1:])
    want = np.where(np.isfinite(want), want, np.inf)
    k = 1 + (thr[None, :] < want[:, None]).sum(-1)
    arc = arcl[np.clip(slot + k, 0, n - 1)] - s0
    arc_ok = slot + k <= n - 1
    arc = np.where(arc > 0, arc, 1.0)
    r = rho / arc
    free = theta is None
    if free:
        theta = _inv_sinc(r)
    half = 0.5 if back > 0 else 0.0
    arc = np.where(arc_ok, arc + back, arc)
    r = rho / arc
    ll = _ll_free(r, k + half, p) if free else _ll(r, theta, k + half, p)
    g = ll - p["occ"] * (k - 1) - p["bend"] * theta * theta + p["out"]
    ok = mask & arc_ok & (rho <= arc * (1.0 + p["slack"]))
    g = np.where(ok, g, -np.inf)
    if merge is None:
        return g, k, theta
    merged = np.zeros(rho.shape, bool)
    if kmax >= 2:
        # the mean of the markers of slots k and k + 1 lies half way between them
        mid = 0.5 * (arc_k[:-1] + arc_k[1:])
        km = 1 + (0.5 * (mid[:-1] + mid[1:])[None, :] < want[:, None]).sum(-1)
        arc_m = mid[km - 1] + back
        gm = (_ll(rho / arc_m, theta, km + 0.5 + half, p)
              - p["occ"] * (km - 1 + MERGE_OCCLUSIONS)
              - p["bend"] * theta * theta + p["out"])
        merged = merge & (rho <= arc_m * (1.0 + p["slack"])) & (gm > g)
        g, k = np.where(merged, gm, g), np.where(merged, km, k)
    return g, k, theta, merged


def _kink(rho, gap, mask, p):
    """Gains and angles of candidates read as a one-slot kink at the current marker, the
    tangent free (dlojax.field.kink_gain)."""
    if gap <= 0:
        return np.full(rho.shape, -np.inf), np.zeros(rho.shape)
    r = rho / gap
    theta = _inv_sinc(r)
    g = _ll_free(r, 1.0, p) - p["bend"] * theta * theta + p["out"] - p["kink"]
    return np.where(mask & (r <= 1.0), g, -np.inf), theta


def _top(opts, k):
    idx = np.argsort(-opts, kind="stable")[:k]
    return opts[idx], idx


def _turn(d, rho, u1, tan, arc, arc_last, p):
    """Nats a smooth step pays for turning off the circle's direction (see
    dlojax.field.turn_cost): rotate the tangent on about the normal of (u1, tan)."""
    nrm = np.cross(u1, tan)
    sn = _norm(nrm)
    half = math.atan2(sn, float(np.dot(u1, tan)))
    inward = np.cross(nrm / sn, tan) if sn > 1e-9 else np.zeros(3)
    turn = half * _div(arc, arc_last)
    c = _div((d @ tan) * np.cos(turn) + (d @ inward) * np.sin(turn), rho)
    return -np.log((1.0 - p["floor"]) * np.exp(-p["kappa"] * (1.0 - c)) + p["floor"])


def _walk(pts, valid, start, arcl, p, k_beam, max_skip, tangent, merges=True, force=None):
    m, n = pts.shape[0], arcl.shape[0]
    rho0 = _norm(pts - pts[start])
    mask0 = valid.copy()
    mask0[start] = False
    if force is not None:  # a given chain: the next step only to its next detection
        mask0 &= np.arange(m) == (force[1] if len(force) > 1 else -1)
    g0, k0, th0 = _gain(rho0, None, mask0, 0, arcl, p, max_skip)
    opts = np.concatenate([g0, [-p["occ"] * (n - 1)]])
    k_step = k_beam
    if k_beam == 1:  # a greedy walk keeps two first steps, each walked greedily
        k_beam = min(FIRST_STEPS, m + 1)
    top, idx = _top(opts, k_beam)
    beam = []
    for sc, i in zip(top, idx, strict=True):
        e = dict(score=sc, alive=True, cur=start, prev=start, prev2=start, npts=1, slot=0,
                 arc_last=1.0, tan=np.zeros(3), visited=np.zeros(m, bool),
                 order=-np.ones(n, int), head=[start], gain0=0.0, bend=0.0, back=0.0,
                 skipped=False)
        e["visited"][start] = True
        e["order"][0] = start
        if i == m or not np.isfinite(sc):  # stop, or no detection within reach
            e["alive"] = False
        else:
            e.update(cur=int(i), npts=2, slot=int(k0[i]), arc_last=arcl[k0[i]],
                     gain0=g0[i], bend=th0[i] ** 2, head=[start, int(i)])
            e["visited"][i] = True
            e["order"][k0[i]] = i
        beam.append(e)

    def walk_on(beam, k_beam):
        for _ in range(max(n - 2, 0)):
            cands = []
            for e in beam:
                pc = pts[e["cur"]]
                d = pts - pc
                rho = _norm(d)
                chord = pc - pts[e["prev"]]
                cn = _norm(chord)
                a1 = _inv_sinc(_div(cn, e["arc_last"]))
                u1 = _div(chord, cn)
                cone = np.abs(_acos(_div(d @ u1, rho)) - a1)
                mask = valid & ~e["visited"] & e["alive"]
                if force is not None:
                    nxt = force[e["npts"]] if e["npts"] < len(force) else -1
                    mask &= np.arange(m) == nxt
                # merges once the tangent is known (see dlojax.labeling)
                merge = mask & (e["npts"] >= 3) & merges
                if tangent == "chord" or e["npts"] < 3 or e["skipped"]:
                    theta = cone
                else:
                    theta = _acos(_div(d @ e["tan"], rho))
                g, k, _, mg = _gain(rho, theta, mask, e["slot"], arcl, p, max_skip, e["back"],
                                    merge)
                if tangent == "either":  # per candidate, the better of circle and cone
                    gc, kc, _, mc = _gain(rho, cone, mask, e["slot"], arcl, p, max_skip,
                                          e["back"], merge)
                    better = gc > g
                    g, k = np.where(better, gc, g), np.where(better, kc, k)
                    mg = np.where(better, mc, mg)
                    theta = np.where(better, cone, theta)
                    if e["npts"] >= 3 and not e["skipped"] and e["back"] <= 0:
                        s = e["slot"]
                        arc = arcl[np.minimum(s + k, n - 1)] - arcl[s]
                        g = g - _turn(d, rho, u1, e["tan"], arc, e["arc_last"], p)
                    # or a kink at the current marker, not from a merged detection
                    s = e["slot"]
                    gap = arcl[s + 1] - arcl[s] if s < n - 1 else 0.0
                    gk, thk = _kink(rho, gap, mask & (e["npts"] >= 2) & (e["back"] <= 0), p)
                    better = gk > g
                    g, k = np.where(better, gk, g), np.where(better, 1, k)
                    mg = mg & ~better
                    theta = np.where(better, thk, theta)
                stop = e["score"] + (-p["occ"] * (n - 1 - e["slot"]) if e["alive"] else 0.0)
                cands.append((np.concatenate([e["score"] + g, [stop]]), g, k, theta, a1, u1,
                              mg))
            opts = np.concatenate([c[0] for c in cands])
            if k_beam == 1:
                idx = np.array([int(np.argmax(opts))])
                top = opts[idx]
            else:
                # pruning ranks by score plus what the chain could still gain (see
                # dlojax.labeling); the best stopped chain is always kept
                hs = []
                for e, c in zip(beam, cands):
                    left = int((valid & ~e["visited"]).sum()) - 1
                    ns = e["slot"] + c[2] + c[6].astype(int)
                    h = p["out"] * np.minimum(n - 1 - ns, left)
                    hs.append(np.concatenate([np.where(e["alive"], h, 0.0), [0.0]]))
                rank = opts + np.concatenate(hs)
                stay = np.arange(len(beam)) * (m + 1) + m
                rank[stay[np.argmax(opts[stay])]] = np.inf
                idx = np.argsort(-rank, kind="stable")[:k_beam]
                top = opts[idx]
            new = []
            for sc, i in zip(top, idx, strict=True):
                par, j = divmod(int(i), m + 1)
                e = beam[par]
                e2 = dict(e, score=sc, visited=e["visited"].copy(), order=e["order"].copy(),
                          head=list(e["head"]))
                if j == m or not np.isfinite(sc):  # stop, or a chain that never had a score
                    e2["alive"] = False
                    new.append(e2)
                    continue
                _, g, k, theta, a1, u1, mg = cands[par]
                kk, merged = int(k[j]), bool(mg[j])
                pc, q = pts[e["cur"]], pts[j]
                if tangent in ("circle", "either"):
                    tan = _circle_tangent(pts[e["prev"]], pc, q)
                elif tangent == "reflect":
                    u2 = _div(q - pc, _norm(q - pc))
                    w = u2 - np.dot(u2, u1) * u1
                    wn = _norm(w)
                    w = w / wn if wn > 1e-9 else np.zeros(3)
                    t_cone = math.cos(a1) * u1 + math.sin(a1) * w
                    tan = _reflect(e["tan"] if e["npts"] >= 3 else t_cone, u2)
                else:
                    tan = e["tan"]
                first = e["slot"] + kk  # a merge is of slots first and first + 1
                ns = first + int(merged)
                back = 0.5 * (arcl[ns] - arcl[first]) if merged else 0.0
                e2.update(bend=e["bend"] + theta[j] ** 2, cur=j, prev=e["cur"], prev2=e["prev"],
                          npts=e["npts"] + 1, slot=ns, tan=tan, back=back,
                          arc_last=arcl[first] + back - (arcl[e["slot"]] - e["back"]),
                          skipped=(arcl[first] - arcl[e["slot"]]
                                   > 1.5 * (arcl[first] - arcl[first - 1])))
                e2["visited"][j] = True
                if not merged:
                    e2["order"][ns] = j
                if len(e2["head"]) < 4:
                    e2["head"].append(j)
                new.append(e2)
            beam = new
        return beam

    if k_step == 1 and k_beam > 1:
        beam = [x for e in beam for x in walk_on([e], 1)]
    else:
        beam = walk_on(beam, k_beam)

    for e in beam:  # re-score the first step, judged backwards like the others
        if not np.isfinite(e["score"]) or e["npts"] < 3:
            continue
        h = e["head"]
        p0, p1, p2 = pts[h[0]], pts[h[1]], pts[h[2]]
        k0_ = int(np.argmax(e["order"] == h[1]))
        s2 = int(np.argmax(e["order"] == h[2]))
        d = p0 - p1
        rho = _norm(d)
        arc = arcl[k0_] if k0_ > 0 else 1.0
        chord = p1 - p2
        cn = _norm(chord)
        a1 = _inv_sinc(_div(cn, arcl[s2] - arc))
        theta = abs(float(_acos(_div(d @ _div(chord, cn), rho))) - float(a1))
        if tangent != "chord" and e["npts"] >= 4:
            tb = _circle_tangent(pts[h[3]], p2, p1)
            theta = float(_acos(_div(np.dot(d, tb), rho)))
        g = (_ll(rho / arc, theta, k0_, p) - p["bend"] * theta**2 - p["occ"] * (k0_ - 1)
             + p["out"])
        if (tangent == "either" and e["npts"] >= 4
                and not arcl[s2] - arc > 1.5 * (arcl[k0_ + 1] - arc)):
            g = g - float(_turn(d[None], np.array([rho]), _div(chord, cn), tb, arc,
                                arcl[s2] - arc, p)[0])
        if tangent == "either" and k0_ == 1:  # or a kink at the second point
            g = max(float(g), float(_kink(np.array([rho]), arc, np.array([True]), p)[0][0]))
        e["score"] = e["score"] + float(g) - e["gain0"]
    return beam


def _end_theta(pe, p1, p2, arc1, npts, q, tangent):
    d = q - pe
    rho = _norm(d)
    chord = pe - p1
    cn = _norm(chord)
    a1 = float(_inv_sinc(_div(cn, arc1 if arc1 > 0 else 1.0)))
    if tangent != "chord" and npts >= 3:
        t = _circle_tangent(p2, p1, pe)
        return rho, float(_acos(_div(np.dot(d, t), rho)))
    return rho, abs(float(_acos(_div(np.dot(d, _div(chord, cn)), rho))) - a1)


def _anchor_fit(pts, e, anchor, arcl, p, tangent):
    """(fit, rev, h0) of the anchor at slot 0 (see dlojax.labeling._anchor_fit)."""
    n = arcl.shape[0]
    if not np.isfinite(e["score"]):
        return 0.0, False, 0
    order, last = e["order"], e["slot"]
    if e["npts"] < 2:  # one detection: no tangent, the angle that puts it on the locus
        ends = [(_norm(pts[order[0]] - anchor), None)]
    else:
        slot = {int(r): s for s, r in enumerate(order) if r >= 0}
        h = e["head"]
        p2a = pts[h[2]] if len(h) > 2 else pts[h[0]]
        ends = [
            _end_theta(pts[h[0]], pts[h[1]], p2a, arcl[slot[h[1]]], e["npts"], anchor, tangent),
            _end_theta(pts[e["cur"]], pts[e["prev"]], pts[e["prev2"]], e["arc_last"],
                       e["npts"], anchor, tangent),
        ]
    g1 = arcl[1] - arcl[0] if n > 1 else 1.0
    best = (-np.inf, False, 0)
    for end, (rho, theta) in enumerate(ends):
        back = e["back"] if end == 1 else 0.0  # a chain that ends in a merge
        for hh in range(0, n - last):
            if back > 0:  # the merge lies half a gap short of its slot: a field step
                arc = arcl[hh] + back
                if rho > arc * (1.0 + p["slack"]):
                    continue
                f = float(_ll(rho / arc, theta, hh + 0.5, p)) - p["bend"] * theta**2
            elif hh == 0:
                f = (-0.5 * (rho / g1) ** 2 / p["s11"] - math.log(2.0 * math.pi)
                     - 0.5 * p["logdet"])
            else:
                if rho > arcl[hh] * (1.0 + p["slack"]):
                    continue
                r = rho / arcl[hh]
                th = float(_inv_sinc(r)) if theta is None else theta
                ll = _ll_free(r, hh, p) if theta is None else _ll(r, th, hh, p)
                f = float(ll) - p["bend"] * th**2
            if f > best[0]:
                best = (f, end == 1, hh)
    return best


def _last_skip(pts, order, npts, arcl, p, tangent, max_skip):
    """(order, gain): the placed chain's last skip judged again over the free slots
    after it (see dlojax.labeling._last_skip)."""
    n = len(order)
    seen = [s for s in range(n) if order[s] >= 0]
    free = n - 1 - seen[-1]
    skips = [i for i in range(1, len(seen)) if seen[i] - seen[i - 1] > 1]
    if free == 0 or not skips or npts != len(seen):
        return order, 0.0
    i = skips[-1]  # seen[i] is the first detection after the last skip
    if i >= 2:  # the tangent at the base, from the detections before it
        end, inner = seen[i - 1], seen[i - 2]
        inner2 = seen[i - 3] if i >= 3 else None
        target = seen[i]
    elif i + 1 < len(seen):  # the base is the first detection: from the far side
        end, inner = seen[i], seen[i + 1]
        inner2 = seen[i + 2] if i + 2 < len(seen) else None
        target = seen[i - 1]
    else:
        return order, 0.0
    circle = abs(end - inner) == 1 and inner2 is not None
    rho, theta = _end_theta(pts[order[end]], pts[order[inner]],
                            pts[order[inner2 if inner2 is not None else inner]],
                            abs(arcl[end] - arcl[inner]), 3 if circle else 2,
                            pts[order[target]], tangent)
    base, k = seen[i - 1], seen[i] - seen[i - 1]
    lls = []
    for d in range(free + 1):
        arc = arcl[base + k + d] - arcl[base]
        if d > 0 and (rho > arc * (1.0 + p["slack"]) or k + d > max_skip):
            lls.append(-np.inf)
            continue
        lls.append(float(_ll(rho / arc, theta, k + d, p)))
    grow = int(np.argmax(lls))
    if grow == 0:
        return order, 0.0
    moved = -np.ones(n, int)
    moved[:seen[i]] = order[:seen[i]]
    moved[seen[i] + grow:] = order[seen[i]:n - grow]
    return moved, lls[grow] - lls[0]


def _end_scores(pts, valid, spacing):
    m = pts.shape[0]
    out = np.full(m, -np.inf)
    for i in range(m):
        if not valid[i]:
            continue
        d = pts - pts[i]
        rho = _norm(d)
        u = d / np.where(rho > 1e-12, rho, 1.0)[:, None]
        near = valid & (rho > 0.3 * spacing) & (rho < 1.3 * spacing)
        if m - 1 > END_NEIGHBOURS:  # the nearest of the ring, as dlojax.labeling
            keep = np.argsort(np.where(near, rho, np.inf), kind="stable")[:END_NEIGHBOURS]
            near = near & np.isin(np.arange(m), keep)
        c = u[near] @ u[near].T
        np.fill_diagonal(c, 1.0)  # a direction with itself is no pair
        out[i] = min(c.min(), 1.0) if c.size else ISOLATED
    return out


def _frame(points, arcl, p, anchor, beam, max_skip, tangent, n_starts, tie_margin, spacing,
           early_exit, merges, force=None):
    m, n = points.shape[0], arcl.shape[0]
    empty = np.all(np.isnan(points), axis=1)
    valid = np.all(np.isfinite(points), axis=1)
    fail = Labeling(-np.ones(n, int), -np.ones(m, int), -np.inf, False, None, 0.0)
    if np.any(~valid & ~empty):
        return fail._replace(status=FrameStatus.NON_FINITE)
    fewest = 1 if anchor is not None else 2  # the anchor places a lone detection
    if valid.sum() < fewest:
        return fail._replace(status=FrameStatus.TOO_FEW)
    pts = np.where(valid[:, None], points, 0.0)
    k_beam = beam
    ranked = not (n_starts is None or n_starts >= m)
    routes = {}
    if force is not None:  # walked from either end of the given chain
        starts, ranked = [force[0], force[-1]], False
        routes = {force[0]: list(force), force[-1]: list(force[::-1])}
    elif not ranked:
        starts = range(m)
    else:
        es = _end_scores(pts, valid, spacing)
        if anchor is not None:
            da = np.where(valid, _norm(pts - anchor), np.inf)
            es[int(np.argmin(da))] = np.inf
        # ties broken by the distance from the detections' centroid, the farthest first
        far = np.where(valid, _norm(pts - pts[valid].mean(0)), -np.inf)
        starts = np.lexsort((-far, -es))[:n_starts]

    walked = {}

    def chains(pairs, read_merges=False):
        """Chains of (start, first-step rank) pairs, rank None for all of a start's."""
        entries = []
        for s, r in pairs:
            key = (int(s), read_merges)
            if key not in walked:  # each start walked once, its ranks shared out
                walked[key] = [e if valid[s] else dict(e, score=-np.inf)
                               for e in _walk(pts, valid, int(s), arcl, p, k_beam, max_skip,
                                              tangent, read_merges, routes.get(int(s)))]
            entries.extend(walked[key] if r is None else walked[key][r:r + 1])
        scores = np.array([e["score"] for e in entries])
        fits = None
        if anchor is not None:
            fits = [_anchor_fit(pts, e, anchor, arcl, p, tangent) for e in entries]
            scores = scores + np.array([f[0] for f in fits])
        return entries, scores, fits

    def placed(c, i):
        entries, _, fits = c
        order_rel, last = entries[i]["order"], entries[i]["slot"]
        if anchor is not None:
            rev, h0 = fits[i][1], fits[i][2]
        else:
            rev = _norm(pts[entries[i]["cur"]]) < _norm(pts[order_rel[0]])
            h0 = 0
        order = -np.ones(n, int)
        for k in range(n):
            r = k - h0
            if 0 <= r <= last:
                order[k] = order_rel[last - r if rev else r]
        return order

    def joined(a, b):
        return (a[0] + b[0], np.concatenate([a[1], b[1]]),
                None if anchor is None else a[2] + b[2])

    def choose(c):
        entries, scores, _ = c
        best = scores.max()
        bends = np.array([e["bend"] for e in entries])
        pick = int(np.argmin(np.where(scores >= best - tie_margin, bends, np.inf)))
        return pick, best

    starts = list(starts)
    c = None
    if early_exit and ranked and k_beam == 1 and n_starts > EARLY_STARTS:
        # the early exit of dlojax.labeling.label_frame: a group is one first-step rank
        # of a block of EARLY_STARTS starts; done when the first group's chains (the
        # best first step of each of the most end-like starts) are all the chosen one,
        # with all N markers labelled
        ranks = range(min(FIRST_STEPS, m + 1))
        blocks = [starts[i:i + EARLY_STARTS] for i in range(0, len(starts), EARLY_STARTS)]
        groups = [[(s, r) for s in blk] for blk in blocks for r in ranks]
        first = chains(groups[0])
        pick, best = choose(first)
        mine = placed(first, pick)
        same = all(np.array_equal(placed(first, q), mine) for q in range(len(groups[0])))
        complete = first[0][pick]["npts"] == n
        sure = same and complete and np.isfinite(first[1]).all()
        if not sure and complete:
            # the walk back from the far end of the choice (best first step)
            back = chains([(first[0][pick]["cur"], 0)])
            sure = np.isfinite(back[1][0]) and np.array_equal(placed(back, 0), mine)
        if sure:
            c = first
        else:
            # every group, then the first block's groups again reading merges
            c = first
            for grp in groups[1:]:
                c = joined(c, chains(grp))
            if merges:
                for r in ranks:
                    c = joined(c, chains([(s, r) for s in blocks[0]], True))
    if c is None:
        c = chains([(s, None) for s in starts])
        if merges:  # the first starts again (every one if not ranked), reading merges
            again = starts[:EARLY_STARTS] if ranked else starts
            c = joined(c, chains([(s, None) for s in again], True))
    pick, best = choose(c)
    if not np.isfinite(best):
        return fail._replace(status=FrameStatus.NO_CHAIN)
    e = c[0][pick]
    if e["npts"] < fewest:
        return fail._replace(status=FrameStatus.NO_CHAIN)
    order, regain = _last_skip(pts, placed(c, pick), e["npts"], arcl, p, tangent, max_skip)
    seen = [k for k in range(n) if order[k] >= 0]
    if anchor is not None and seen and (_norm(pts[order[seen[0]]] - anchor)
                                        > (arcl[seen[0]] + spacing) * (1.0 + p["slack"])):
        return fail._replace(status=FrameStatus.NO_CHAIN)  # beyond the cable's reach
    scores = c[1]
    labels = -np.ones(m, int)
    for slot, row in enumerate(order):
        if row >= 0:
            labels[row] = slot
    score = scores[pick] + regain - p["out"] * (valid.sum() - 1)
    return Labeling(order, labels, score, True, FrameStatus.OK, np.nan)


def in_doubt(points, lab, arcl, p):
    """:func:`dlojax.labeling.chain_doubt`, one frame, loops over slots and rows
    (``lab``: ok, order, labels of the frame; ``p``: :func:`field_values`)."""
    if not lab.ok:
        return True
    n = arcl.shape[0]
    valid = np.all(np.isfinite(points), axis=1)
    seen = [k for k in range(n) if lab.order[k] >= 0]
    at = {k: points[lab.order[k]] for k in seen}
    reach = 1.0 + p["slack"]
    for h in range(n):  # a hidden slot a left-out detection could fill
        if lab.order[h] >= 0:
            continue
        nbs = [k for k in (max([k for k in seen if k < h], default=None),
                           min([k for k in seen if k > h], default=None)) if k is not None]
        for row in np.where(valid & (lab.labels < 0))[0]:
            if nbs and all(_norm(points[row] - at[k]) <= abs(arcl[h] - arcl[k]) * reach
                           for k in nbs):
                return True
    # a hidden slot between seen ones, and a detection left out within a gap of an end
    # of the chain that is not the merge of two hidden slots in a row
    interior = [h for h in range(n) if lab.order[h] < 0 and seen and seen[0] < h < seen[-1]]
    gap = arcl[-1] / max(n - 1, 1) * reach
    for row in np.where(valid & (lab.labels < 0))[0] if interior else ():
        near = any(_norm(points[row] - at[k]) <= gap for k in (seen[0], seen[-1]))
        merge = any(b - a == 3 and all(_norm(points[row] - at[k]) <= arcl[b] - arcl[a]
                                       for k in (a, b))
                    for a, b in zip(seen[:-1], seen[1:], strict=True))
        if near and not merge:
            return True
    for a, b in zip(seen[:-1], seen[1:], strict=True):  # spans no longer than their arcs allow
        if _norm(at[b] - at[a]) > (arcl[b] - arcl[a]) * reach:
            return True
    for a in seen:  # sharp turns between consecutive one-gap chords
        if a + 2 in at and a + 1 in at:
            u, v = _unit(at[a + 1] - at[a]), _unit(at[a + 2] - at[a + 1])
            if np.dot(u, v) < math.cos(TURN_DOUBT):
                return True
    return False


def label_reference(points, spec: DLOSpec, params=None, anchor=None, *, options=None,
                    tie_margin=1.0) -> Labeling:
    """Numpy, per-frame version of :func:`dlojax.labeling.label` (same arguments;
    ``options`` None: the defaults).

    Returns a :class:`dlojax.spec.Labeling` of numpy arrays with a leading batch axis.
    """
    from dlojax.field import default_params
    from dlojax.labeling import DEFAULT_OPTIONS

    o = DEFAULT_OPTIONS if options is None else options
    beam, tangent, n_starts, early_exit, merges = (o.beam, o.tangent, o.n_starts,
                                                   o.early_exit, o.merges)
    pts = np.asarray(points, float)
    if pts.ndim == 2:
        pts = pts[None]
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (M, 3) or (B, M, 3), got {pts.shape}")
    b = pts.shape[0]
    if params is None:
        params = default_params(spec)
    p = field_values(params)
    arcl = np.asarray(spec.arclengths, float)
    spacing = float(spec.mean_spacing)
    max_skip = spec.n_markers - 1 if o.max_skip is None else o.max_skip
    anchors = None if anchor is None else np.broadcast_to(np.asarray(anchor, float), (b, 3))
    # which beam and starts the wide search walks is the labeler's rule, not its algorithm
    wide_beam, wide_starts = o.wide(anchors is not None)
    res = []
    for i in range(b):
        a = None if anchors is None else anchors[i]
        lab = _frame(pts[i], arcl, p, a, beam, max_skip, tangent, n_starts, tie_margin,
                     spacing, early_exit, merges)
        if wide_beam and in_doubt(pts[i], lab, arcl, p):
            wide = _frame(pts[i], arcl, p, a, wide_beam, max_skip, tangent, wide_starts,
                          tie_margin, spacing, False, merges)
            lab = wide if wide.score > lab.score else lab
        res.append(lab)
    return Labeling(
        order=np.stack([r.order for r in res]).astype(np.int32),
        labels=np.stack([r.labels for r in res]).astype(np.int32),
        score=np.array([r.score for r in res], float),
        ok=np.array([r.ok for r in res], bool),
        status=np.array([r.status for r in res], np.int32),
        # the reference chooses the chain; how sure the labeler is (the confidence, and
        # the frames it calls in doubt) is tested against the truth, not mirrored here
        confidence=np.array([r.confidence for r in res], float),
    )


def chain_score(points, order, spec: DLOSpec, params=None, anchor=None, *, options=None):
    """The labeler's own score of a given chain, one frame: :func:`label_reference`'s
    walk restricted at each step to the chain's next detection, from either end of it
    (the likelier kept), without merges, its anchor fit, last skip and outliers scored as
    the labeler scores its choice. For telling a search that missed a likelier chain
    from a score that prefers a wrong one.

    Args:
        points: (M, 3) metres, NaN rows empty; order: (N,) row of each slot, -1 hidden.
        options: a :class:`dlojax.labeling.LabelOptions`, of which the walk reads
            ``max_skip`` and ``tangent`` (None: the defaults).

    Returns:
        ``(score, placed)``: nats (``-inf`` where the walk cannot follow the chain), and
        the (N,) order the walk puts the chain's rows in, which differs from ``order``
        where the walk reads a step over other slot counts (a gap read as two).
    """
    from dlojax.field import default_params
    from dlojax.labeling import DEFAULT_OPTIONS

    o = DEFAULT_OPTIONS if options is None else options
    pts = np.asarray(points, float)
    rows = [int(r) for r in np.asarray(order) if r >= 0]
    n = spec.n_markers
    if pts.ndim != 2 or pts.shape[-1] != 3 or len(np.asarray(order)) != n or not rows:
        raise ValueError("chain_score takes one frame (M, 3) and an order (N,) with a row")
    p = field_values(default_params(spec) if params is None else params)
    arcl = np.asarray(spec.arclengths, float)
    ms = n - 1 if o.max_skip is None else o.max_skip
    a = None if anchor is None else np.asarray(anchor, float)
    lab = _frame(pts, arcl, p, a, 1, ms, o.tangent, None, 1.0, float(spec.mean_spacing),
                 False, False, force=rows)
    return float(lab.score), np.asarray(lab.order)
