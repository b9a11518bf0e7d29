"""End to end on small simulated scans: simulate -> posegraph-map run -> compare with truth/.

The scenarios are the shipped `paper` and `faults` walls cut down (fewer codes and captures,
640x480) so the whole file runs in about a minute on two cores.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from posegraph_map import cli
from small_scenes import write_small_scenario

pytestmark = pytest.mark.slow


def _small(base: str, folder, name: str, **faults) -> object:
    return write_small_scenario(folder / f"{name}.yaml", name, 8, base, **faults)


@pytest.fixture(scope="module")
def small_paper(tmp_path_factory):
    from posegraph_map.simulator import simulate

    base = tmp_path_factory.mktemp("e2e")
    session = base / "session"
    simulate(_small("paper", base, "paper-small"), session, seed=3)
    out = base / "out"
    assert cli.main(["run", str(session), "--out", str(out), "--quiet"]) == 0
    return session, out, json.loads((out / "report.json").read_text())


def test_every_code_is_mapped_and_beats_the_paper_method(small_paper):
    session, out, report = small_paper
    truth = yaml.safe_load((session / "truth" / "faults.yaml").read_text()) if (session / "truth" / "faults.yaml").exists() else {}
    assert not truth  # no planted faults here
    ours, paper = report["accuracy"]["posegraph_map"], report["accuracy"]["paper_method"]
    assert ours["qr"]["codes_found"] == ours["qr"]["codes_true"]
    assert ours["qr"]["rmse_mm"] < paper["qr"]["rmse_mm"]
    assert ours["hand_eye"]["rotation_deg"] < paper["hand_eye"]["rotation_deg"]
    assert ours["cameras"]["position_median_mm"] < paper["cameras"]["position_median_mm"]
    assert ours["map"]["p95_mm"] < paper["map"]["p95_mm"]
    # the reported QR sigmas are not wildly over-confident
    assert max(ours["qr"]["mean_normalised_sq_error_xyz"]) < 10.0
    # a hand that turns holds no hand-eye direction: neither method's identifiable frame removes one
    for method in (ours, paper):
        for frame in ("without_unobservable_base_z", "without_unobservable_scale"):
            assert not any(k.startswith(("held", "with_held", "removed_held")) for k in method.get(frame, {}))
        assert "held" not in method.get("hand_eye_identifiable", {})


def test_qr_map_rows_match_the_report(small_paper):
    _, out, report = small_paper
    rows = (out / "qr_map.csv").read_text().strip().splitlines()[1:]
    assert len(rows) == report["codes"]["found"]
    for row in rows:
        fields = row.split(",")
        sigmas = [float(v) for v in fields[4:7]]
        assert all(0 < s < 0.05 for s in sigmas)
        assert int(fields[7]) >= 1


def test_cameras_csv_is_the_colour_camera_the_report_scores(small_paper):
    """cameras.csv is the colour camera (spec: frame ``camera``), and the report's camera accuracy is that of the
    written file against truth/cameras.csv; cameras.tum holds the same poses."""
    from posegraph_map.evaluation import camera_accuracy
    from posegraph_map.geometry import matrix_from_quat_xyzw
    from posegraph_map.session import read_cameras_csv

    session, out, report = small_paper
    written = read_cameras_csv(out / "cameras.csv")
    assert camera_accuracy(written, read_cameras_csv(session / "truth" / "cameras.csv")) == pytest.approx(
        report["accuracy"]["posegraph_map"]["cameras"])
    reg = report["hand_eye"]["observability"]["colour_depth_registration"]["rotation_rad"]
    assert np.linalg.norm(reg) > 0  # a registration was composed (else the frames coincide and this checks little)
    tum = [line.split() for line in (out / "cameras.tum").read_text().splitlines() if not line.startswith("#")]
    assert len(tum) == len(written)
    tum_R = [matrix_from_quat_xyzw(np.array(t[4:8], float)) for t in tum]
    for T in written.values():
        assert any(np.allclose(R, T[:3, :3], atol=1e-7) for R in tum_R)


def test_planted_faults_are_flagged(tmp_path):
    from posegraph_map.simulator import simulate

    session = tmp_path / "session"
    simulate(_small("faults", tmp_path, "faults-small", motion_blur=0, duplicate_texts=0), session, seed=4)
    planted = yaml.safe_load((session / "truth" / "faults.yaml").read_text())
    out = tmp_path / "out"
    assert cli.main(["run", str(session), "--out", str(out), "--quiet", "--set", "output.recording=false"]) == 0
    report = json.loads((out / "report.json").read_text())
    flagged = set(report["flagged_captures"])
    for entry in planted.get("corrupted_pose", []):
        assert entry["id"] in flagged
    for cid in planted.get("empty_depth", []):
        assert cid in flagged
    assert planted.get("corrupted_pose") and planted.get("empty_depth")


@pytest.fixture(scope="module")
def two_stations(tmp_path_factory):
    """Two crawler stations of `large` around the flat/concave junction, one code shot from both."""
    from posegraph_map.simulator import simulate
    from posegraph_map.simulator.config import load_scenario

    base = tmp_path_factory.mktemp("e2e-stations")
    data = load_scenario("large").model_dump(mode="json")
    data.update(name="two-stations", stations=[{"u_m": 2.5}, {"u_m": 4.1}])
    data["wall"]["sections"] = data["wall"]["sections"][:3]
    data["random_codes"].update(count=4, shared_per_pair=2, sizes_mm=[30, 50, 80, 100])
    data["captures"].update(far_per_station=7, near_per_code=1)
    data["imaging"]["resolution"] = "640x480"
    path = base / "two.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    session = base / "session"
    simulate(path, session, seed=0)
    out = base / "out"
    assert cli.main(["run", str(session), "--out", str(out), "--quiet"]) == 0
    return json.loads((out / "report.json").read_text())


def test_two_stations_are_joined_by_one_pair_factor_and_beat_the_paper_method(two_stations):
    report = two_stations
    links = report["station_links"]
    assert [f["stations"] for f in links["factors"]] == [[0, 1]]
    assert 1 <= links["factors"][0]["rank"] <= 6
    pair = next(p for p in links["pairs"] if p["stations"] == [0, 1])
    assert pair["shared_codes"]  # a code decoded from both stations is one landmark
    ours, seed = report["accuracy"]["posegraph_map"], report["accuracy"]["paper_method"]
    g_ours, g_seed = ours["without_unobservable_base_z"], seed["without_unobservable_base_z"]
    assert g_ours["qr_rmse_mm"] < g_seed["qr_rmse_mm"], (g_ours, g_seed)  # identifiable frame
    st = ours["stations"]["per_station"]["1"]
    assert np.isfinite(st["nees"]) and len(st["sigma_mm_xyz"]) == 3
    # honest station uncertainty (issue 14 item 7): the error against the reported 6x6 covariance is a
    # plausible chi-square(6) draw (22.5 = its 99.9 % point), neither overconfident nor a prior left at 5 cm
    assert st["nees"] < 22.5, st
    assert max(st["sigma_mm_xyz"]) < 25.0, st  # the pair factor and the shared codes at least halve the 50 mm prior
    assert isinstance(report["advice"], list)
    assert 0.0 < ours["map"]["wall_within_10mm_fraction"] <= 1.0


def test_hand_eye_diagnosis_agrees_with_the_report(small_paper):
    """benchmarks.hand_eye_diagnosis scores the written hand_eye.yaml as report.json does (identifiable colour
    hand-eye), reads its sigma from the written covariance, and its depth-camera error differs by the planted
    colour-depth registration."""
    from benchmarks.hand_eye_diagnosis import diagnose
    from posegraph_map.geometry import matrix_from_rotvec

    session, out, report = small_paper
    d = diagnose(session, out)
    reported = report["accuracy"]["posegraph_map"]["hand_eye_identifiable"]["rotation_deg"]
    assert np.degrees(np.linalg.norm(d["error_colour_rad"])) == pytest.approx(reported, rel=1e-6, abs=1e-9)
    cov = np.asarray(yaml.safe_load((out / "hand_eye.yaml").read_text())["covariance"], float)
    assert d["sigma_rad"] == pytest.approx(np.sqrt(np.diag(cov)[:3]))
    assert np.linalg.norm(d["planted_registration_rad"]) > 0
    # X^-1 X_id_depth = (X^-1 X_id) R_cd: the two errors are related by the planted turn exactly
    R = matrix_from_rotvec(d["error_colour_rad"]).T @ matrix_from_rotvec(d["planted_registration_rad"])
    assert matrix_from_rotvec(-d["error_depth_rad"]) == pytest.approx(R, abs=1e-12)
