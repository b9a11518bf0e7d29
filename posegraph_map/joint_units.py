"""Are a capture's joint angles radians? Two rules that call them degrees only where they cannot be radians.

The spec wants radians "as the controller reports them", and a continuous joint (JACO2: 1, 4,
5, 6) reports its accumulated angle, any number of turns (13.25 rad is valid). So a size
threshold on the angles rejects real data. Instead:

1. **joint limits**: a limited joint (JACO2: 2 and 3, from the arm model's ``limits_rad``)
   whose value is outside its range read as radians but inside it read as degrees;
2. **forward kinematics**: FK of the angles read as degrees matches the reported hand pose,
   and FK of them read as radians does not.

Anything else is accepted as radians. Each function returns the problem as text (saying which
rule fired) or None; ``session.py`` turns it into an ``InputError`` naming the row.
"""

from __future__ import annotations

import math

import numpy as np

from posegraph_map.geometry import pose_error

# A degree value a little beyond a soft limit (the arm coasts past it) still reads as degrees.
DEGREE_LIMIT_MARGIN_DEG = 3.0
# "FK matches the reported pose": within what a badly calibrated arm still achieves (FACTS.md:
# up to 45 mm worst case); a wrong unit misses by decimetres and tens of degrees.
FK_MATCH_TRANSLATION_M = 0.05
FK_MATCH_ROTATION_RAD = math.radians(6.0)


def limit_rule(arm, q: np.ndarray) -> str | None:
    """Rule 1: a limited joint outside its range in radians but inside it in degrees."""
    for k, (joint, value) in enumerate(zip(arm.joints, np.asarray(q, dtype=float))):
        if joint.continuous or joint.lower_rad is None:
            continue
        lo, hi = joint.lower_rad, joint.upper_rad
        lo_deg, hi_deg = math.degrees(lo), math.degrees(hi)
        inside_rad = lo <= value <= hi
        inside_deg = lo_deg - DEGREE_LIMIT_MARGIN_DEG <= value <= hi_deg + DEGREE_LIMIT_MARGIN_DEG
        if not inside_rad and inside_deg:
            return (
                f"q{k + 1} = {value:g} is outside joint {k + 1}'s range {lo:.3f}..{hi:.3f} rad but inside "
                f"{lo_deg:.0f}..{hi_deg:.0f} deg (rule: joint limits of arm model {arm.name!r})"
            )
    return None


def fk_rule(arm, q: np.ndarray, T_base_hand_reported: np.ndarray) -> str | None:
    """Rule 2: FK matches the reported hand pose only when the angles are read as degrees."""
    q = np.asarray(q, dtype=float)
    T_rad, T_deg = arm.forward_many(np.stack([q, np.radians(q)]))
    t_rad, r_rad = pose_error(T_rad, T_base_hand_reported)
    t_deg, r_deg = pose_error(T_deg, T_base_hand_reported)
    if _matches(t_deg, r_deg) and not _matches(t_rad, r_rad):
        return (
            f"forward kinematics puts the hand {t_rad * 1e3:.0f} mm / {math.degrees(r_rad):.0f} deg from the reported pose "
            f"with the angles read as radians, {t_deg * 1e3:.1f} mm / {math.degrees(r_deg):.2f} deg read as degrees "
            f"(rule: forward kinematics)"
        )
    return None


def fk_mismatch_rows(arm, q_rows: np.ndarray, T_reported_rows: np.ndarray) -> np.ndarray:
    """Indices of the rows whose FK (angles read as radians) misses the reported pose: the only ones rule 2 can fire on."""
    T_fk = arm.forward_many(q_rows)
    t = np.linalg.norm(T_fk[:, :3, 3] - T_reported_rows[:, :3, 3], axis=1)
    R_rel = np.einsum("nji,njk->nik", T_fk[:, :3, :3], T_reported_rows[:, :3, :3])
    cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    r = np.arccos(cos)
    return np.flatnonzero((t > FK_MATCH_TRANSLATION_M) | (r > FK_MATCH_ROTATION_RAD))


def degrees_problem(arm, q: np.ndarray, T_base_hand_reported: np.ndarray, check_fk: bool = True) -> str | None:
    """The first rule that says these joint angles are degrees, as text; None when they can be radians."""
    problem = limit_rule(arm, q)
    if problem is None and check_fk:
        problem = fk_rule(arm, q, T_base_hand_reported)
    if problem is None:
        return None
    return f"joint angles {np.asarray(q, dtype=float).tolist()} cannot be radians, they look like degrees: {problem}; the spec wants radians"


def _matches(t_m: float, r_rad: float) -> bool:
    return t_m <= FK_MATCH_TRANSLATION_M and r_rad <= FK_MATCH_ROTATION_RAD
