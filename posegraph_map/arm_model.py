"""The arm model inside the factor graph: which kinematic parameters the scan identifies.

A real arm's pose error is mostly systematic: wrong DH parameters (every ``a``, ``d``, twist
``alpha`` and joint offset) and gravity sag. The graph therefore carries ONE vector variable,
the correction ``delta`` of the arm parameters the data determine, shared by every arm prior:

    T_base_hand(q_i; delta0 + x) ~= F_i Exp(J_i x)       (F_i = FK(q_i; delta0), hand tangent)

``J_i`` is the identification Jacobian of capture ``i`` (6 x parameters, analytic: each DH
parameter's unit twist carried to the hand frame by the adjoint), precomputed at the linearisation point ``delta0``; the pipeline
re-linearises once at the estimate (the second-order error of a few-mm / few-mrad correction is
micrometres).

Which parameters: the candidates are all four DH parameters of every joint and a gravity-sag
compliance of joints 1-5 (``q_link = q + c tau_gravity(q) / sign``, torque from the arm YAML's
lumped masses), minus two groups no scan can see, left out a priori:

* joint 1's offset and ``d`` turn / lift every pose about the base z axis: the map frame;
* joint 6's offset and ``d`` are the same transform at every joint angle: the hand-eye.

The rest are chosen from the data (Hollerbach & Wampler, "The calibration index and taxonomy
for robot kinematic calibration methods", 1996; Khalil & Dombre's parameter elimination): the
identification Jacobians of all captures are stacked (whitened by the arm-prior covariance,
each column scaled by its prior sigma), the directions of the nuisance variables the other data
cannot tell from the arm model are projected out (a rigid motion of each station's base, the
hand-eye), and the singular values of what is left measure how well the workspace excites each
combination. While the smallest singular value is below the threshold (relative: numerically
dependent; absolute: the data would not shrink its sigma below about half the prior's), the
parameter with the largest share of the weakest combination is dropped, with that combination
as the reason. The observability indices of the kept set are reported (Borm & Menq's O1,
Driels & Pathre's O2 condition ratio, Nahvi & Hollerbach's O3 minimum singular value and O4
noise amplification index).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from posegraph_map.geometry import adjoint, invert, se3_log
from posegraph_map.kinematics import DHArm, gravity_torques

KINDS = ("offset", "d", "a", "alpha", "compliance")
UNITS = {"offset": "rad", "a": "m", "d": "m", "alpha": "rad", "compliance": "rad_per_nm"}
STEP = {"offset": 1e-6, "a": 1e-6, "d": 1e-6, "alpha": 1e-6, "compliance": 1e-6}
GAUGE_REASONS = {
    ("offset", 0): "rotation about the base z axis: the same as turning the map frame (unobservable gauge)",
    ("d", 0): "shift along the base z axis: the same as lifting the map frame (unobservable gauge)",
}


@dataclass(frozen=True)
class Parameter:
    kind: str  # offset | d | a | alpha | compliance
    joint: int  # 0-based

    @property
    def name(self) -> str:
        return f"joint{self.joint + 1}.{self.kind}_{UNITS[self.kind]}"


def candidate_parameters(arm: DHArm, sag: bool = True) -> list[Parameter]:
    """Every DH parameter of every joint and the sag compliance of joints 1..dof-1, minus the a-priori gauge ones."""
    out = []
    last = arm.dof - 1
    for j in range(arm.dof):
        for kind in ("offset", "d", "a", "alpha"):
            if (kind, j) in GAUGE_REASONS or (j == last and kind in ("offset", "d")):
                continue
            out.append(Parameter(kind, j))
    if sag and arm.masses:
        out += [Parameter("compliance", j) for j in range(arm.dof - 1)]
    return out


def a_priori_dropped(arm: DHArm) -> dict[str, str]:
    """The parameters left out before looking at the data, with why."""
    last = arm.dof - 1
    out = {Parameter(k, j).name: why for (k, j), why in GAUGE_REASONS.items()}
    for kind in ("offset", "d"):
        out[Parameter(kind, last).name] = "the same transform at every joint angle: indistinguishable from the hand-eye"
    return out


def corrected_arm(arm: DHArm, params: list[Parameter], delta: np.ndarray) -> DHArm:
    """The arm with the DH part of ``delta`` added (compliances act on the joint angles)."""
    joints = list(arm.joints)
    for p, v in zip(params, delta):
        if p.kind == "compliance" or v == 0.0:
            continue
        j = joints[p.joint]
        joints[p.joint] = {
            "offset": lambda: replace(j, theta_offset_rad=j.theta_offset_rad + v),
            "d": lambda: replace(j, d_m=j.d_m + v),
            "a": lambda: replace(j, a_m=j.a_m + v),
            "alpha": lambda: replace(j, alpha_rad=j.alpha_rad + v),
        }[p.kind]()
    return DHArm(arm.name, tuple(joints), arm.masses)


def sag_torques(arm: DHArm, params: list[Parameter], q_rad: np.ndarray) -> np.ndarray:
    """Gravity torque (N m) about each compliance parameter's joint, nominal arm at the encoder angles."""
    joints = tuple(p.joint for p in params if p.kind == "compliance")
    return gravity_torques(arm, q_rad, joints=joints) if joints and arm.masses else np.zeros(len(joints))


def link_angles(arm: DHArm, params: list[Parameter], delta: np.ndarray, q_rad: np.ndarray, tau_nm: np.ndarray) -> np.ndarray:
    q = np.array(q_rad, dtype=float)
    k = 0
    for p, v in zip(params, delta):
        if p.kind == "compliance":
            q[p.joint] += v * tau_nm[k] / arm.joints[p.joint].theta_sign
            k += 1
    return q


def forward(arm: DHArm, params: list[Parameter], delta: np.ndarray, q_rad: np.ndarray, tau_nm: np.ndarray | None = None) -> np.ndarray:
    """T_base_hand of the corrected arm (DH corrections and sag) at encoder angles ``q_rad``."""
    tau = sag_torques(arm, params, q_rad) if tau_nm is None else tau_nm
    return corrected_arm(arm, params, delta).forward(link_angles(arm, params, delta, q_rad, tau))


# unit twists (rotation first) of each DH parameter, at its place in T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)
_TWIST = {
    "theta": np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
    "d": np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    "a": np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]),
    "alpha": np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
}


def _elementary(theta: float, d: float, a: float, alpha: float) -> dict[str, np.ndarray]:
    """Transform from just after each DH factor of one joint to that joint's output frame (``M2`` below)."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    Rx = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, ca, -sa, 0.0], [0.0, sa, ca, 0.0], [0.0, 0.0, 0.0, 1.0]])
    Tx = np.eye(4)
    Tx[0, 3] = a
    Tz = np.eye(4)
    Tz[2, 3] = d
    after_a = Rx
    after_d = Tx @ Rx
    return {"alpha": np.eye(4), "a": after_a, "d": after_d, "theta": Tz @ after_d}


def identification_jacobian(
    arm: DHArm, params: list[Parameter], delta0: np.ndarray, q_rad: np.ndarray, tau_nm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(FK at delta0, 6 x len(params) Jacobian in the hand tangent: FK(delta0 + dx) ~= FK(delta0) Exp(J dx)).

    Analytic: joint ``i`` is ``T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` with ``theta = sign q +
    offset (+ compliance tau)``; writing the chain as ``P Exp(t xi) M`` at a parameter (``xi`` its
    unit twist, ``M`` the rest of the chain to the hand), its column is ``Ad(M^-1) xi``. An
    offset and a compliance move the same ``theta`` (the compliance times the gravity torque).
    ``tau_nm``: ``sag_torques(arm, params, q_rad)`` when already known (it depends on the pose only).
    """
    tau = sag_torques(arm, params, q_rad) if tau_nm is None else tau_nm
    corrected = corrected_arm(arm, params, delta0)
    q_link = link_angles(arm, params, delta0, q_rad, tau)
    Ts = corrected.joint_transforms(q_link)
    # suffix[i] = T_{i+1} ... T_n: from joint i's output frame to the hand
    suffix = [np.eye(4)] * (len(Ts) + 1)
    for i in range(len(Ts) - 1, -1, -1):
        suffix[i] = Ts[i] @ suffix[i + 1]
    F = suffix[0]
    cache: dict[int, dict[str, np.ndarray]] = {}
    J = np.zeros((6, len(params)))
    k_tau = 0
    for k, p in enumerate(params):
        i = p.joint
        if i not in cache:
            jt = corrected.joints[i]
            theta = jt.theta_sign * q_link[i] + jt.theta_offset_rad
            cache[i] = _elementary(theta, jt.d_m, jt.a_m, jt.alpha_rad)
        slot = "theta" if p.kind in ("offset", "compliance") else p.kind
        M = cache[i][slot] @ suffix[i + 1]
        J[:, k] = adjoint(invert(M)) @ _TWIST[slot]
        if p.kind == "compliance":
            J[:, k] *= tau[k_tau]
            k_tau += 1
    return F, J


def identification_jacobian_numeric(arm: DHArm, params: list[Parameter], delta0: np.ndarray, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``identification_jacobian`` by central differences of the forward kinematics (the check of the analytic one)."""
    tau = sag_torques(arm, params, q_rad)
    F = forward(arm, params, delta0, q_rad, tau)
    F_inv = invert(F)
    J = np.zeros((6, len(params)))
    for k, p in enumerate(params):
        h = STEP[p.kind]
        d = np.zeros(len(params))
        d[k] = h
        plus = se3_log(F_inv @ forward(arm, params, delta0 + d, q_rad, tau))
        minus = se3_log(F_inv @ forward(arm, params, delta0 - d, q_rad, tau))
        J[:, k] = (plus - minus) / (2 * h)
    return F, J


# --------------------------------------------------------------------------- selection


@dataclass
class Selection:
    """The parameters kept for the graph and the ones dropped, each with why."""

    kept: list[Parameter]
    dropped: dict[str, str]
    singular_values: list[float]  # of the kept set, prior-scaled and whitened, nuisance removed
    observability: dict[str, float] = field(default_factory=dict)


def _nuisance_columns(F: dict[int, np.ndarray], station_of: dict[int, int], ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Hand-tangent effect of a station base's rigid motion (6 per station) and of the hand-eye (6), per capture."""
    stations = sorted({station_of[i] for i in ids})
    col = {s: 6 * k for k, s in enumerate(stations)}
    B_base = np.zeros((6 * len(ids), 6 * len(stations)))
    B_he = np.zeros((6 * len(ids), 6))
    for r, i in enumerate(ids):
        B_base[6 * r: 6 * r + 6, col[station_of[i]]: col[station_of[i]] + 6] = adjoint(invert(F[i]))
        B_he[6 * r: 6 * r + 6] = np.eye(6)
    return B_base, B_he


def _project_out(B: np.ndarray, A: np.ndarray) -> np.ndarray:
    Q, s, _ = np.linalg.svd(B, full_matrices=False)
    Q = Q[:, s > 1e-9 * max(s.max(), 1e-300)]
    return A - Q @ (Q.T @ A)


def select_parameters(
    params: list[Parameter],
    F: dict[int, np.ndarray],
    J: dict[int, np.ndarray],
    station_of: dict[int, int],
    cov_hand: dict[int, np.ndarray],
    prior_sigma: np.ndarray,
    min_singular_value: float,
    min_singular_ratio: float,
) -> Selection:
    """Keep the parameters the workspace excites (see the module docstring); name why each other one is dropped."""
    ids = sorted(J)
    if not params or not ids:
        return Selection([], {}, [], {})
    whiten = {i: np.linalg.cholesky(np.linalg.inv(cov_hand[i])).T for i in ids}
    A = np.vstack([whiten[i] @ J[i] for i in ids]) * prior_sigma
    B_base, B_he = _nuisance_columns(F, station_of, ids)
    for r, i in enumerate(ids):  # whitened block by block (a dense 6n x 6n W was 0.3 GB at 1000 captures)
        B_base[6 * r: 6 * r + 6] = whiten[i] @ B_base[6 * r: 6 * r + 6]
        B_he[6 * r: 6 * r + 6] = whiten[i] @ B_he[6 * r: 6 * r + 6]
    A_free = _project_out(np.hstack([B_base, B_he]), A)
    A_no_he = _project_out(B_he, A)
    raw = np.linalg.norm(A, axis=0)
    scale = max(float(raw.max()), 1e-300)
    dropped: dict[str, str] = {}
    kept = []
    for k, p in enumerate(params):
        left = np.linalg.norm(A_free[:, k])
        if raw[k] < 1e-9 * scale:
            dropped[p.name] = ("no gravity torque about this joint's axis in these poses: not excited"
                               if p.kind == "compliance" else "no effect on the hand pose in these poses: not excited")
        elif left < 1e-6 * raw[k]:
            he_only = np.linalg.norm(A_no_he[:, k]) < 1e-6 * raw[k]
            dropped[p.name] = ("the same transform at every joint angle: indistinguishable from the hand-eye" if he_only
                               else "indistinguishable from a rigid motion of the station's base (the map frame) "
                               "combined with the hand-eye")
        else:
            kept.append(k)
    while kept:
        _, s, Vt = np.linalg.svd(A_free[:, kept], full_matrices=False)
        weak_rel = s[-1] < min_singular_ratio * s[0]
        weak_abs = s[-1] < min_singular_value
        if not (weak_rel or weak_abs):
            break
        v = Vt[-1]
        worst = int(np.argmax(np.abs(v)))
        order = np.argsort(-np.abs(v))
        combo = ", ".join(f"{v[m]:+.2f} {params[kept[m]].name}" for m in order[:4] if abs(v[m]) > 0.15)
        why = ("numerically dependent on the others" if weak_rel else
               "the workspace does not excite it enough to beat its prior (posterior sigma above "
               f"{1 / np.sqrt(1 + min_singular_value**2):.2f} of the prior's)")
        dropped[params[kept[worst]].name] = f"{why}: weakest combination {combo} (singular value {s[-1]:.3g}, {s[-1] / s[0]:.2g} of the largest)"
        kept.pop(worst)
    s = np.linalg.svd(A_free[:, kept], compute_uv=False) if kept else np.zeros(0)
    obs = {}
    if len(s):
        obs = {
            "O1_borm_menq": float(np.exp(np.mean(np.log(s))) / np.sqrt(len(ids))),
            "O2_condition_ratio": float(s[-1] / s[0]),
            "O3_min_singular_value": float(s[-1]),
            "O4_noise_amplification": float(s[-1] ** 2 / s[0]),
        }
    return Selection([params[k] for k in kept], dropped, [float(v) for v in s], obs)


# --------------------------------------------------------------------------- graph input


@dataclass
class ArmModelInput:
    """What the graph needs for the shared arm-model variable: per capture FK at delta0 and its Jacobian."""

    names: list[str]
    prior_sigma: np.ndarray  # per kept parameter
    delta0: np.ndarray  # the linearisation point of the kept parameters (the prior's mean is 0 for the total)
    T_base_hand: dict[int, np.ndarray]  # FK(q_i; delta0)
    jacobian: dict[int, np.ndarray]  # 6 x kept, hand tangent


def graph_input(
    params: list[Parameter], kept: list[Parameter], delta0_full: np.ndarray, F: dict[int, np.ndarray],
    J: dict[int, np.ndarray], prior_sigma_full: np.ndarray,
) -> ArmModelInput:
    idx = [params.index(p) for p in kept]
    return ArmModelInput(
        names=[p.name for p in kept],
        prior_sigma=prior_sigma_full[idx],
        delta0=delta0_full[idx],
        T_base_hand=dict(F),
        jacobian={i: Ji[:, idx] for i, Ji in J.items()},
    )


def prior_sigmas(params: list[Parameter], sigma_angle_rad: float, sigma_length_m: float, sigma_compliance: float) -> np.ndarray:
    by = {"offset": sigma_angle_rad, "alpha": sigma_angle_rad, "a": sigma_length_m, "d": sigma_length_m,
          "compliance": sigma_compliance}
    return np.array([by[p.kind] for p in params])


# --------------------------------------------------------------------------- calibration in the graph


@dataclass(frozen=True)
class CalibrationSettings:
    """Prior sigmas of the corrections and the selection thresholds (``config.ArmPriorConfig``)."""

    sigma_angle_rad: float = 0.01
    sigma_length_m: float = 0.005
    sigma_compliance_rad_per_nm: float = 0.002
    sag: bool = True
    min_singular_value: float = 2.0
    min_singular_ratio: float = 1e-4
    max_posterior_ratio: float = 0.5


def _scaled_cov(cov: np.ndarray, scales: dict[str, float]) -> np.ndarray:
    d = np.sqrt([scales.get("arm_rotation", 1.0)] * 3 + [scales.get("arm_translation", 1.0)] * 3)
    return cov * np.outer(d, d)


def calibrate_in_graph(
    arm: DHArm,
    joints_rad: dict[int, np.ndarray],
    station_of: dict[int, int],
    cov_hand: dict[int, np.ndarray],
    solve,
    settings: CalibrationSettings = CalibrationSettings(),
    first_pass=None,
):
    """Solve the graph with the shared arm-model variable; returns (graph result, report dict).

    ``solve(arm_model_input, variance_scales)`` runs the factor graph; ``first_pass`` (same call, default
    ``solve``) runs pass 1, of whose result only the variance scales and the arm model are read (a solve
    without the map's covariances: ``backend.graph.refine_graph(covariances=False)``). Pass 1 keeps every
    candidate that is not numerically dependent; pass 2 re-linearises at its estimate and
    re-selects with the arm-prior noise the data showed (variance components); parameters whose
    posterior sigma is still above ``max_posterior_ratio`` of the prior are dropped last
    (the other data, not just the arm's own geometry, decide).
    """
    params = candidate_parameters(arm, settings.sag)
    prior = prior_sigmas(params, settings.sigma_angle_rad, settings.sigma_length_m, settings.sigma_compliance_rad_per_nm)
    ids = sorted(joints_rad)
    delta = np.zeros(len(params))

    tau = {i: sag_torques(arm, params, joints_rad[i]) for i in ids}  # the nominal arm's: fixed per pose

    def linearise(d):
        FJ = {i: identification_jacobian(arm, params, d, joints_rad[i], tau[i]) for i in ids}
        return {i: FJ[i][0] for i in ids}, {i: FJ[i][1] for i in ids}

    F, J = linearise(delta)
    sel = select_parameters(params, F, J, station_of, cov_hand, prior, 0.0, settings.min_singular_ratio)
    passes = [{"pass": 1, "kept": len(sel.kept), "criterion": "numerically independent"}]
    graph = (first_pass or solve)(graph_input(params, sel.kept, delta, F, J, prior), None)
    scales = dict(graph.variance_components.get("scales", {}))
    delta = _full(params, graph.arm_model)

    cov2 = {i: _scaled_cov(cov_hand[i], scales) for i in ids}
    F, J = linearise(delta)
    sel = select_parameters(params, F, J, station_of, cov2, prior, settings.min_singular_value, settings.min_singular_ratio)
    dropped = dict(sel.dropped)
    for _ in range(3):
        keep = {p.name for p in sel.kept}
        moved = [k for k, p in enumerate(params) if p.name not in keep and delta[k] != 0.0]
        if moved:
            delta[moved] = 0.0
            F, J = linearise(delta)
        graph = solve(graph_input(params, sel.kept, delta, F, J, prior), scales)
        scales = dict(graph.variance_components.get("scales", scales))
        passes.append({"pass": len(passes) + 1, "kept": len(sel.kept),
                       "criterion": f"singular value >= {settings.min_singular_value} with the re-estimated arm noise"
                       if len(passes) == 1 else f"posterior sigma <= {settings.max_posterior_ratio} of the prior"})
        delta = _full(params, graph.arm_model)
        sig = np.sqrt(np.clip(np.diag(graph.arm_model["cov"]), 0, None))
        ratio = sig / graph.arm_model["prior_sigma"]
        weak = [(n, r) for n, r in zip(graph.arm_model["names"], ratio) if not r <= settings.max_posterior_ratio]
        if not weak:
            break
        for n, r in weak:
            dropped[n] = f"the scan does not determine it: posterior sigma {r:.2f} of the prior's"
        sel = Selection([p for p in sel.kept if p.name not in {n for n, _ in weak}], dropped, sel.singular_values, sel.observability)
    s_final = _final_singular_values(params, sel.kept, F, J, station_of, {i: _scaled_cov(cov_hand[i], scales) for i in ids}, prior)
    report = calibration_report(arm, graph, dropped, s_final, passes, len(params))
    return graph, report


def _final_singular_values(params, kept, F, J, station_of, cov, prior) -> Selection:
    idx = [params.index(p) for p in kept]
    sub = [params[k] for k in idx]
    return select_parameters(sub, F, {i: Ji[:, idx] for i, Ji in J.items()}, station_of, cov, prior[idx], 0.0, 0.0)


def _full(params: list[Parameter], arm_result: dict) -> np.ndarray:
    out = np.zeros(len(params))
    names = [p.name for p in params]
    for n, v in zip(arm_result["names"], arm_result["delta"]):
        out[names.index(n)] = v
    return out


def calibration_report(arm: DHArm, graph, dropped: dict[str, str], final: Selection, passes: list[dict], n_candidates: int) -> dict:
    """report.json ``arm_calibration``: what was identified (value, sigma, prior sigma) and what was dropped, why."""
    a = graph.arm_model
    sig = np.sqrt(np.clip(np.diag(a["cov"]), 0, None))
    identified = {n: {"value": float(v), "sigma": float(s), "prior_sigma": float(p)}
                  for n, v, s, p in zip(a["names"], a["delta"], sig, a["prior_sigma"])}
    return {
        "method": "in-graph: one arm-model variable shared by every arm prior (arm_model.py)",
        "candidates": n_candidates,
        "identified": identified,
        "dropped": {n: why for n, why in {**a_priori_dropped(arm), **dropped}.items() if n not in identified},
        "singular_values": final.singular_values,
        "observability": final.observability,
        "passes": passes,
        "variance_scales": {k: float(v) for k, v in graph.variance_components.get("scales", {}).items()},
    }
