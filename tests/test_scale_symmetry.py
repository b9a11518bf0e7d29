"""The common length scale no scan separates, on the graph the project builds (backend.depth_scale on, an arm model).

Scaling the arm (its model's lengths, the hand-eye translation) and the world by ``1 + eps`` and the depth camera's
scale by ``1 - eps`` changes no measurement. In the sensor-world graph that is one direction of its variables
(``depth_scale.common_scale_generator``); along it every measurement factor's whitened error stays as it is to first
order and only the priors change, so the data carry no information about the scale, and the graph's posterior /
prior sigma of it is 1 (``depth_scale.common_scale_ratio``, in ``GraphResult.depth_scale['common_scale']``).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from posegraph_map import arm_model as am
from posegraph_map.backend import depth_scale as ds
from posegraph_map.backend import graph as gr
from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.stations import StationEdge
from posegraph_map.datatypes import IcpEdge, QRObservation, Station
from posegraph_map.geometry import invert, make_T, se3_exp, transform_points
from posegraph_map.kinematics import load_arm
from posegraph_map.testing.graph_scene import PAPER_T_HAND_CAMERA

HOME = np.array([4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233])
PRIOR_TYPES = ds.PRIOR_FACTOR_TYPES


def _scene(seed: int = 4, per_station: int = 24):
    """Two stations of one as-built arm (DH errors planted), QR codes and ICP edges from the true cameras, a pair factor."""
    rng = np.random.default_rng(seed)
    arm = load_arm("kinova-j2n6s300")
    params = [p for p in am.candidate_parameters(arm, sag=False)]
    delta_true = rng.normal(0, 1.5e-3, len(params))
    S_true = {0: np.eye(4), 1: make_T(None, [0.6, 0.0, 0.0]) @ se3_exp(np.array([0, 0, 0.01, 0.01, -0.02, 0.0]))}
    Y = PAPER_T_HAND_CAMERA
    q = {i: HOME + rng.uniform(-0.5, 0.5, 6) for i in range(2 * per_station)}
    station_of = {i: i // per_station for i in q}
    sigma_arm = 5e-4  # per-pose arm noise (m, rad), as the arm factors claim it
    W = {i: S_true[station_of[i]] @ am.forward(arm, params, delta_true, qi) @ se3_exp(rng.normal(0, sigma_arm, 6)) @ Y
         for i, qi in q.items()}
    # keep what the workspace excites (the selection's job on a real session): drop the numerically dependent column
    kept = [p for p in params if (p.kind, p.joint) not in (("d", 2),)]
    sigma = am.prior_sigmas(params, 1e-3, 5e-3, 1e-3)

    def model_at(delta0_kept: np.ndarray | None = None):
        """The arm model linearised at a correction of the kept parameters (the pipeline's second pass)."""
        delta0 = np.zeros(len(params))
        if delta0_kept is not None:
            delta0[[params.index(p) for p in kept]] = delta0_kept
        F, J = {}, {}
        for i, qi in q.items():
            F[i], J[i] = am.identification_jacobian(arm, params, delta0, qi)
        return am.graph_input(params, kept, delta0, F, J, sigma)

    model = model_at()
    captures = [gr.CaptureInput(i, station_of[i], model.T_base_hand[i], np.eye(6) * sigma_arm**2) for i in q]
    stations = [Station(0, S_true[0], 0.0, 0.0), Station(1, make_T(None, [0.6, 0.0, 0.0]), 0.02, 0.05)]
    qr = []
    ids = sorted(q)
    for j, i in enumerate(ids[::2]):
        p_world = transform_points(W[i], np.array([[rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.5]]))[0]
        for k in (i, (i + 1) % len(ids), (i + 3) % len(ids)):
            p_cam = transform_points(invert(W[k]), p_world[None])[0] + rng.normal(0, 3e-4, 3)
            qr.append(QRObservation(k, f"code{j}", np.zeros((4, 2)), np.zeros(2), p_cam / np.linalg.norm(p_cam), False,
                                    p_cam, np.eye(3) * 5e-4**2))
    info = np.eye(6) / 2e-4**2
    edges = [IcpEdge(i, j, invert(W[i]) @ W[j] @ se3_exp(rng.normal(0, 2e-4, 6)), info, rank=6, fitness=1.0,
                     inlier_rmse_m=0.0, overlap=1.0) for i in q for j in q if i < j and (j - i) in (1, 5)
             and station_of[i] == station_of[j]]
    T_a_b = invert(S_true[0]) @ S_true[1]
    pair = StationEdge(0, 1, T_a_b, np.diag([1e6, 1e6, 1e6, 1e6, 1e6, 1e2]), 5, 1.0, 0.9, 0.002, False,
                       np.eye(6)[:, 5:], np.zeros(3), 0.5)
    return captures, stations, Y @ se3_exp(np.array([0.01, -0.01, 0.02, 0.004, -0.003, 0.002])), qr, edges, model_at, [pair]


def _built_and_solved(scene, config):
    """The graph ``refine_graph`` builds (``graph._build``, same inputs), solved, the arm model re-linearised at the
    first estimate and solved again (as the pipeline does), with its records."""
    captures, stations, Y_nominal, qr, edges, model_at, pairs = scene
    by_station = {st.id: st for st in stations}
    T_wc = {c.id: by_station[c.station].T_world_base @ c.T_base_hand @ Y_nominal for c in captures}
    groups, _ = gr.associate(qr, T_wc, config)
    origin = stations[0].T_world_base[:3, 3].copy()
    model = model_at()
    for _ in range(2):
        graph_model = ds.augmented_arm_model(model, {c.id: c.T_base_hand for c in captures}, config.depth_scale_sigma)
        graph, initial, records, _ = gr._build(captures, by_station, Y_nominal, qr, groups, edges, config, [],
                                               graph_model, pairs, origin)
        values = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
        model = model_at(np.asarray(model.delta0) + np.asarray(values.atVector(gr.A))[:-1])
    return graph, values, records, graph_model


def _moved(values: gtsam.Values, columns, v: np.ndarray) -> gtsam.Values:
    out = gtsam.Values(values)
    for key, cols in columns.items():
        d = v[cols]
        kind = chr(gtsam.Symbol(key).chr())
        if kind in ("c", "s", "h", "o"):
            out.update(key, values.atPose3(key).retract(d))
        elif kind in ("l", "q"):
            out.update(key, np.asarray(values.atPoint3(key), float) + d)
        else:
            out.update(key, np.asarray(values.atVector(key), float) + d)
    return out


def _whitened(factor, values) -> np.ndarray:
    return factor.noiseModel().whiten(factor.unwhitenedError(values))


def _change_per_factor(graph, values, records, v, h=1e-5) -> tuple[dict[str, float], dict[str, float]]:
    """Central difference of every factor's whitened error along ``v``: its squared norm summed per factor type, the
    measurements' and the priors' apart (the information along ``v``)."""
    from posegraph_map.backend.consider import key_columns

    columns = key_columns(values)
    plus, minus = _moved(values, columns, h * v), _moved(values, columns, -h * v)
    kind = {rec.index: rec.type for rec in records}
    data, prior = {}, {}
    for i in range(graph.size()):
        f = graph.at(i)
        d = (_whitened(f, plus) - _whitened(f, minus)) / (2 * h)
        t = kind.get(i, "qr_tie")
        share = prior if t in PRIOR_TYPES else data
        share[t] = share.get(t, 0.0) + float(d @ d)
    return data, prior


@pytest.fixture(scope="module")
def solved():
    config = BackendConfig(depth_scale=True, camera_model=False)
    scene = _scene()
    return scene, config, _built_and_solved(scene, config)


def test_the_arm_model_reproduces_a_scale_of_every_hand_pose(solved):
    (_, _, _, _, _, model_at, _), _, (_, _, _, graph_model) = solved
    fit = ds.arm_scale_reproduction(graph_model)
    assert fit.fit < 1e-6  # the kept lengths with the base height (n_base) and the tool length (n_hand_eye): exact
    assert np.linalg.norm(fit.n_base[3:]) > 0.1  # joint 1's d (0.27 m) is not in the model: the base carries it
    # without the depth scale's entry the same direction is the arm model's alone
    assert ds.arm_scale_reproduction(model_at()).fit < 1e-6


def test_no_measurement_changes_along_the_common_scale_only_the_priors(solved):
    from posegraph_map.backend.consider import key_columns

    _, _, (graph, values, records, graph_model) = solved
    v = ds.common_scale_generator(values, key_columns(values), graph_model, np.eye(4))
    data, prior = _change_per_factor(graph, values, records, v)
    total_prior = sum(prior.values())
    assert {"arm_model", "station"} <= set(prior) and total_prior > 1e4  # the depth scale's and the arm lengths' priors
    assert {"arm", "qr_point", "qr_tie", "icp", "station_pair"} <= set(data)
    # the measurements' whitened errors: unchanged to first order (their information along v < 1e-4 of the priors');
    # what is left is the linearised arm model's second order (M Exp(J x) at the few-mm correction x)
    assert sum(data.values()) < 1e-4 * total_prior, (data, total_prior)


def test_other_directions_change_the_measurements(solved):
    """The test can fail: the depth scale alone, or the arm's lengths alone, or the map alone scaled, are seen."""
    from posegraph_map.backend.consider import key_columns

    _, _, (graph, values, records, graph_model) = solved
    columns = key_columns(values)
    v = ds.common_scale_generator(values, columns, graph_model, np.eye(4))
    a = columns[gr.A]
    depth_only = np.zeros_like(v)
    depth_only[a.stop - 1] = -1.0
    arm_only = v.copy()
    arm_only[a.stop - 1] = 0.0
    for w in (depth_only, arm_only):
        data, prior = _change_per_factor(graph, values, records, w)
        assert data["arm"] > 0.1 * sum(prior.values()), (data, prior)
    # the map scaled about the fixed base (cameras, codes, stations), the sensor and the arm not: every QR point and
    # ICP edge sees it
    from posegraph_map.backend.identifiable import scale_generator_pose

    map_only = np.zeros_like(v)
    for key, cols in columns.items():
        kind = chr(gtsam.Symbol(key).chr())
        if kind in ("c", "s"):
            map_only[cols] = scale_generator_pose(values.atPose3(key).matrix(), np.zeros(3))
        elif kind == "l":
            map_only[cols] = np.asarray(values.atPoint3(key), float)
    data, _ = _change_per_factor(graph, values, records, map_only)
    assert data["qr_tie"] > 1e3 and data["icp"] > 1e3 and data["station_pair"] > 1e3, data


def test_the_graph_reports_the_scale_held_by_its_priors_alone():
    """refine_graph's own figure: posterior / prior sigma of the common scale 1 (>= evaluation.HELD_RATIO_MIN), the
    measurements' information along it ~0, the depth-scale prior and the arm lengths' holding it; with a metric arm
    (no arm model: its nominal lengths a length reference) the same graph determines the scale."""
    from posegraph_map.evaluation import HELD_RATIO_MIN

    captures, stations, Y_nominal, qr, edges, model_at, pairs = _scene()
    config = BackendConfig(depth_scale=True, camera_model=False)
    first = gr.refine_graph(captures, stations, Y_nominal, qr, edges, config, arm_model=model_at(), station_edges=pairs)
    model = model_at(first.arm_model["delta"])  # re-linearised at the estimate, as the pipeline does
    est = gr.refine_graph(captures, stations, Y_nominal, qr, edges, config, arm_model=model, station_edges=pairs)
    cs = est.depth_scale["common_scale"]
    assert cs["ratio"] >= HELD_RATIO_MIN and cs["ratio"] == pytest.approx(1.0, abs=2e-3), cs
    assert cs["data_over_prior_information"] < 1e-4, cs
    assert cs["by_factor"]["depth_scale_prior"] > 0.05 and cs["by_factor"]["arm_model"] > 0.05, cs
    assert cs["arm_fit"] < 1e-6
    metric = gr.refine_graph(captures, stations, Y_nominal, qr, edges, config, station_edges=pairs)
    cm = metric.depth_scale["common_scale"]
    assert cm["ratio"] < 0.5 and cm["data_over_prior_information"] > 3, cm
