"""TUM and easy_handeye exports: each conversion checked both ways."""

from __future__ import annotations

import numpy as np
import yaml

from posegraph_map.exports import cameras_tum_text, easy_handeye_dict, easy_handeye_text
from posegraph_map.geometry import T_from_xyz_quat, make_T, matrix_from_rotvec
from posegraph_map.importers.poses import read_tum


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return {i: make_T(matrix_from_rotvec(rng.normal(0, 1.5, 3)), rng.uniform(-1, 1, 3)) for i in range(n)}


def test_cameras_tum_round_trip_in_time_order(tmp_path):
    T = _poses(6)
    times = {0: 5.0, 1: 1.0, 2: 3.5, 3: 3.5, 4: 0.25, 5: 9.0}
    path = tmp_path / "cameras.tum"
    path.write_text(cameras_tum_text(T, times))
    traj = read_tum(path)
    order = sorted(T, key=lambda i: (times[i], i))
    assert [t for t, _ in traj] == [times[i] for i in order]
    for (_, Tr), i in zip(traj, order):
        assert np.allclose(Tr, T[i], atol=1e-12)
    for line in path.read_text().splitlines()[1:]:
        assert len(line.split()) == 8 and float(line.split()[7]) >= 0.0  # qw last, non-negative


def test_easy_handeye_yaml_both_ways():
    for T in _poses(5, seed=1).values():
        for eye_on_hand in (True, False):
            d = yaml.safe_load(easy_handeye_text(T, eye_on_hand))
            assert d == easy_handeye_dict(T, eye_on_hand)
            assert d["parameters"]["eye_on_hand"] is eye_on_hand
            assert set(d["parameters"]) == {"namespace", "move_group_namespace", "move_group", "eye_on_hand", "robot_base_frame",
                                            "robot_effector_frame", "tracking_base_frame", "tracking_marker_frame"}
            tr = d["transformation"]
            assert np.allclose(T_from_xyz_quat([tr["x"], tr["y"], tr["z"]], [tr["qx"], tr["qy"], tr["qz"], tr["qw"]]), T, atol=1e-12)
