"""benchmarks.scale_diagnosis: the arm's effective scale against the truth, the common scale's figures from report.json."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from benchmarks import scale_diagnosis as sd
from posegraph_map.geometry import make_T, se3_exp
from posegraph_map.kinematics import DHArm, load_arm

HOME = np.array([4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233])


def test_similarity_scale_reads_back_a_planted_scale_whatever_the_rotation_and_shift():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(50, 3))
    T = se3_exp(np.array([0.3, -0.2, 1.0, 0.5, 2.0, -1.0]))
    moved = 1.0031 * p @ T[:3, :3].T + T[:3, 3]
    assert sd._similarity_scale(p, moved) == pytest.approx(1.0031, abs=1e-12)
    assert sd._similarity_scale(p, p + rng.normal(0, 1e-3, p.shape)) == pytest.approx(1.0, abs=1e-3)


def test_arm_effective_scale_of_an_arm_with_every_length_longer():
    """Every a and d 0.4 % longer scales every hand position about the base by 0.4 %; turned joint zeros (2 mrad each,
    the as-built simulator's size; no length) change the shape, hardly the scale (0.016 % here); the hand-eye's
    translation scales the camera positions as the arm only if it grows too."""
    rng = np.random.default_rng(3)
    nominal = load_arm("kinova-j2n6s300")
    longer = DHArm(nominal.name, tuple(replace(j, a_m=1.004 * j.a_m, d_m=1.004 * j.d_m) for j in nominal.joints))
    turned = DHArm(nominal.name, tuple(replace(j, theta_offset_rad=j.theta_offset_rad + 0.002) for j in nominal.joints))
    q = [HOME + rng.uniform(-0.6, 0.6, 6) for _ in range(40)]
    Y = make_T(None, [0.0, 0.055, -0.065])
    Y_longer = make_T(None, 1.004 * Y[:3, 3])
    d = sd.arm_effective_scale(nominal, longer, q, Y, Y_longer)
    assert d["hand"] == pytest.approx(0.4, abs=1e-6) and d["camera"] == pytest.approx(0.4, abs=1e-6)
    assert abs(sd.arm_effective_scale(nominal, turned, q, Y, Y)["hand"]) < 0.05
    assert abs(sd.arm_effective_scale(nominal, longer, q, Y, Y)["camera"] - 0.4) > 0.005  # the hand-eye left unscaled
