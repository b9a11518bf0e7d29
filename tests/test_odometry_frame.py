"""The station priors' frame (backend.graph._odometry_frame): free about the fixed base's z, as the arm's joint 1 is."""

from __future__ import annotations

import dataclasses

import numpy as np

from posegraph_map.backend.config import BackendConfig
from posegraph_map.backend.graph import refine_graph
from posegraph_map.evaluation import fit_base_similarity, station_accuracy
from posegraph_map.geometry import Rz
from posegraph_map.testing.graph_scene import make_scene

FAST = dict(variance_components=False, outlier_refit_rounds=0, camera_model=False, consider_sensor_errors=False)
JOINT1_ZERO_RAD = 0.01  # the arm's joint 1 reads 10 mrad off: every station's cameras turn about that station's base z


def chain_with_turned_arm(seed: int, joint1_zero_rad: float = JOINT1_ZERO_RAD):
    """Five stations 0.6 m apart (the far one 2.4 m from the fixed one) whose odometry priors are honest (5 mm, 2 mrad,
    drawn at those sigmas), and an arm whose joint-1 zero is off: the hand poses it reports are the true ones turned
    by -joint1_zero_rad about the base z axis. Codes and capture ICP edges are as seen by the true cameras."""
    scene = make_scene(seed=seed, n_stations=5, captures_per_station=20, n_landmarks=30, icp_neighbours=2,
                       arm_sigma_translation_m=3e-4, arm_sigma_rotation_rad=np.radians(0.02),
                       hand_eye_offset_translation_m=0.002, hand_eye_offset_rotation_rad=np.radians(0.2),
                       station_sigma_translation_m=0.005, station_sigma_rotation_rad=0.002,
                       station_offset_translation_m=0.005, station_offset_rotation_rad=0.002,
                       qr_sigma_at_half_metre_m=2e-4)
    turn = np.eye(4)
    turn[:3, :3] = Rz(-joint1_zero_rad)
    captures = [dataclasses.replace(c, T_base_hand=turn @ c.T_base_hand) for c in scene.captures]
    return dataclasses.replace(scene, captures=captures)


def identifiable_station_nees(scene, result) -> float:
    """Mean station NEES after the map's unobservable turn about the fixed base's z (and its lift) is fitted to the
    cameras and removed, as report.json's identifiable frame does (``evaluation.station_accuracy``)."""
    ids = sorted(result.T_world_camera)
    C = np.array([result.T_world_camera[i][:3, 3] for i in ids])
    Ct = np.array([scene.truth_T_world_camera[i][:3, 3] for i in ids])
    fit = fit_base_similarity(C, Ct, False)  # the fixed base is the world frame here
    acc = station_accuracy(result.T_world_base, result.cov_world_base, scene.truth_T_world_base, scene.truth_T_world_base[0],
                           float(np.degrees(fit.rotation_rad)), fit.shift_m * 1e3)
    return acc["nees_mean"]


def test_a_turned_joint_one_bends_the_chain_unless_the_priors_frame_may_turn():
    """The data's map is the true one turned about the fixed base by the arm's joint-1 error, the moving stations'
    positions with it (24 mm at 2.4 m); the odometry priors (5 mm) in the true frame resist and bend the chain, and the
    stations' NEES in the identifiable frame is far beyond 6. With the priors given in a frame that may turn about the
    fixed base's z (``odometry_frame_free``) the turn is the map's gauge again: over seeded draws the NEES is about 6."""
    bent, free = [], []
    for seed in (1, 2, 3, 4):
        scene = chain_with_turned_arm(seed)
        for out, on in ((bent, False), (free, True)):
            result = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges,
                                  BackendConfig(**FAST, odometry_frame_free=on))
            assert ("odometry_frame" in result.residuals) == on
            out.append(identifiable_station_nees(scene, result))
    assert np.mean(bent) > 12.0 and min(bent) > 9.0  # overconfident on every draw
    assert all(f < b for f, b in zip(free, bent))
    assert 3.0 < np.mean(free) < 9.0 and max(free) < 12.6  # honest: 6 on average, each below chi2(6)'s 95 % quantile


def test_without_a_turned_arm_the_free_frame_costs_little():
    """An honest arm: the frame's turn is then only what the odometry's own errors suggest, and leaving it to them
    costs a little of the stations' world accuracy (under 1.5x over seeded draws) and no honesty (NEES mean below 10)."""
    errors, nees = {False: [], True: []}, []
    for seed in (1, 2, 3, 4):
        scene = chain_with_turned_arm(seed, joint1_zero_rad=0.0)
        for on in (False, True):
            result = refine_graph(scene.captures, scene.stations, scene.T_hand_camera_nominal, scene.qr, scene.edges,
                                  BackendConfig(**FAST, odometry_frame_free=on))
            errors[on].append(max(np.linalg.norm(result.T_world_base[k][:3, 3] - scene.truth_T_world_base[k][:3, 3])
                                  for k in (1, 2, 3, 4)))
            if on:
                nees.append(identifiable_station_nees(scene, result))
    assert np.mean(errors[True]) < 1.5 * np.mean(errors[False])
    assert np.mean(nees) < 10.0
