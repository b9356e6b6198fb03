"""Form factors and shadow terms of one emitter seen from one receiver: Bunnell's disk terms, the exact form factor
of a triangle clipped to the receiver's horizon (Hoberock & Jia's near field) and a triangle's solid angle (winding
numbers).

Conventions: ``v`` is the unit vector from the receiver to the emitter, ``r`` their distance, ``A`` the emitter
area, ``n_e``/``n_r`` the emitter/receiver normals. An emitter whose normal points away from the receiver
(``dot(n_e, v) > 0``) shows the receiver its back side, which is what casts shadows in Bunnell's method.
"""

import warp as wp

from warp_ao.kernels.elements import SIDE_BACK, SIDE_FRONT, SIDE_INVERTED

wp.set_module_options({"enable_backward": False})

SHADOW_LISTING_14_1 = wp.constant(0)
"""GPU Gems 2 listing 14-1: ``(1 - 1/sqrt(1 + A/(pi r^2))) * sat(dot(n_e, v)) * sat(4 dot(n_r, v))``."""
SHADOW_FORM_FACTOR = wp.constant(1)
"""Cosine form factor of a disk: ``A cos_e cos_r / (pi r^2 + A)``."""


@wp.func
def emitter_cosine(side: wp.int32, cos_e: float):
    if side == SIDE_BACK:
        return wp.clamp(cos_e, 0.0, 1.0)
    if side == SIDE_FRONT or side == SIDE_INVERTED:
        return wp.clamp(-cos_e, 0.0, 1.0)
    return wp.min(wp.abs(cos_e), 1.0)


@wp.func
def winding_term(dipole: wp.vec3, d: wp.vec3, r2: float, area: float, is_leaf: bool):
    """Solid angle / 4 pi that an oriented area element subtends (its winding-number share), as a dipole.

    A leaf's distance is softened by its own disk radius so that a receiver touching it does not blow up.
    """
    soft = r2
    if is_leaf:
        soft = r2 + area / wp.pi
    return wp.dot(dipole, d) / (4.0 * wp.pi * soft * wp.sqrt(soft))


@wp.func
def shadow_term(shadow: wp.int32, r2: float, cos_e: float, cos_r: float, area: float):
    """Fraction of the receiver's cosine-weighted hemisphere that one emitter disk blocks (before weighting)."""
    if shadow == SHADOW_LISTING_14_1:
        return (1.0 - 1.0 / wp.sqrt(1.0 + area / (wp.pi * r2))) * cos_e * wp.clamp(4.0 * cos_r, 0.0, 1.0)
    return area * cos_e * wp.clamp(cos_r, 0.0, 1.0) / (wp.pi * r2 + area)


@wp.func
def edge_term(n: wp.vec3, a: wp.vec3, b: wp.vec3):
    """One edge's share of Lambert's polygon form factor (times 2 pi), seen from the origin with normal n."""
    la = wp.length(a)
    lb = wp.length(b)
    if la <= 0.0 or lb <= 0.0:
        return 0.0
    ua = a / la
    ub = b / lb
    c = wp.cross(ua, ub)
    lc = wp.length(c)
    if lc <= 1.0e-12:
        return 0.0
    # atan2 keeps the angle accurate when the edge is seen nearly end-on (acos loses it near 1 in float32).
    return wp.atan2(lc, wp.dot(ua, ub)) * wp.dot(n, c / lc)


@wp.func
def clipped_triangle_form_factor(n: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Exact cosine form factor of a triangle (corners relative to the receiver) clipped to the receiver's upper
    half-space: Lambert's formula over the clipped polygon, whose closing edge runs in the tangent plane."""
    total = float(0.0)
    exit_point = wp.vec3(0.0)
    entry_point = wp.vec3(0.0)
    crossings = int(0)
    for k in range(3):
        p0 = a
        p1 = b
        if k == 1:
            p0 = b
            p1 = c
        elif k == 2:
            p0 = c
            p1 = a
        h0 = wp.dot(p0, n)
        h1 = wp.dot(p1, n)
        if h0 >= 0.0 and h1 >= 0.0:
            total += edge_term(n, p0, p1)
        elif h0 >= 0.0:
            x = p0 + (p1 - p0) * (h0 / (h0 - h1))
            total += edge_term(n, p0, x)
            exit_point = x
            crossings += 1
        elif h1 >= 0.0:
            x = p0 + (p1 - p0) * (h0 / (h0 - h1))
            total += edge_term(n, x, p1)
            entry_point = x
            crossings += 1
    if crossings == 2:
        total += edge_term(n, exit_point, entry_point)
    return wp.abs(total) / (2.0 * wp.pi)


@wp.func
def triangle_winding(qa: wp.vec3, qb: wp.vec3, qc: wp.vec3):
    """Solid angle / 4 pi of the triangle (qa, qb, qc) seen from the origin, signed by its winding: positive when
    its normal (qb - qa) x (qc - qa) points away from the origin (Van Oosterom and Strackee)."""
    la = wp.length(qa)
    lb = wp.length(qb)
    lc = wp.length(qc)
    numerator = wp.dot(qa, wp.cross(qb, qc))
    denominator = la * lb * lc + wp.dot(qa, qb) * lc + wp.dot(qa, qc) * lb + wp.dot(qb, qc) * la
    return wp.atan2(numerator, denominator) / (2.0 * wp.pi)
