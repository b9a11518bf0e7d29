"""benchmarks.byte_identity: the comparison says identical only for the same bytes, and names what is missing."""

from __future__ import annotations

from benchmarks.byte_identity import DELIVERABLES, compare, main


def _outputs(folder, texts):
    folder.mkdir()
    for name, text in zip(DELIVERABLES, texts):
        (folder / name).write_text(text)
    return folder


def test_identical_files_compare_identical(tmp_path):
    a = _outputs(tmp_path / "a", ["text,x\nA,1.0\n", "id\n1\n", "T: [1]\n"])
    b = _outputs(tmp_path / "b", ["text,x\nA,1.0\n", "id\n1\n", "T: [1]\n"])
    assert compare(a, b) == {name: "identical" for name in DELIVERABLES}


def test_one_byte_of_difference_and_a_missing_file_are_reported(tmp_path):
    a = _outputs(tmp_path / "a", ["text,x\nA,1.0\n", "id\n1\n", "T: [1]\n"])
    b = _outputs(tmp_path / "b", ["text,x\nA,1.1\n", "id\n1\n"])
    verdict = compare(a, b)
    assert verdict["qr_map.csv"] == "DIFFERENT"
    assert verdict["cameras.csv"] == "identical"
    assert verdict["hand_eye.yaml"] == "missing after"


def test_a_folder_that_is_not_a_session_exits_2(tmp_path, capsys):
    assert main(["--before", "HEAD", "--after", "HEAD", str(tmp_path)]) == 2
    assert "not a session folder" in capsys.readouterr().err


def test_number_difference_is_the_largest_change_of_a_number(tmp_path):
    from benchmarks.byte_identity import number_difference

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    a.write_text("id,x,y\n0,1.5,-2e-3\n1,210.0,3\n")
    b.write_text("id,x,y\n0,1.5,-2.5e-3\n1,210.0,3\n")
    c.write_text("id,x\n0,1.5\n")
    assert number_difference(a, b).startswith("largest difference 0.0005 ")
    assert "another layout" in number_difference(a, c)


def test_report_differences_per_section_leave_the_clocks_out(tmp_path):
    import json

    from benchmarks.byte_identity import report_differences

    base = {"accuracy": {"qr": {"rmse_mm": 3.0, "codes": 44}}, "hand_eye": {"sigma": [0.5, 0.7]},
            "timings_s": {"graph": 9.0}, "station_links": {"timings_s": {"registration_s": 11.0}, "pairs": 7},
            "warnings": ["a"]}
    other = json.loads(json.dumps(base))
    other["hand_eye"]["sigma"][1] = 0.7000007
    other["timings_s"]["graph"] = 4.0
    other["station_links"]["timings_s"]["registration_s"] = 5.0
    other["warnings"] = ["b"]
    (tmp_path / "a.json").write_text(json.dumps(base))
    (tmp_path / "b.json").write_text(json.dumps(other))
    rows = dict(report_differences(tmp_path / "a.json", tmp_path / "b.json"))
    assert rows["accuracy"] == "identical" and rows["station_links"] == "identical" and "timings_s" not in rows
    assert rows["hand_eye"].startswith("largest relative difference 1e-06 at /sigma[1]")
    assert rows["warnings"].startswith("1 non-numbers differ")


def test_report_differences_see_a_number_turned_nan_and_keep_keys_that_only_contain_a_clock_name(tmp_path):
    import json

    from benchmarks.byte_identity import report_differences

    base = {"accuracy": {"qr": {"rmse_mm": 3.0}}, "front_end": {"cached_codes": 4, "cache": {"hits": 1}}}
    other = json.loads(json.dumps(base))
    other["accuracy"]["qr"]["rmse_mm"] = float("nan")
    other["front_end"]["cached_codes"] = 5  # contains "cache" but is not the clock key "cache"
    other["front_end"]["cache"]["hits"] = 9  # under the "cache" key: left out
    (tmp_path / "a.json").write_text(json.dumps(base))
    (tmp_path / "b.json").write_text(json.dumps(other))
    rows = dict(report_differences(tmp_path / "a.json", tmp_path / "b.json"))
    assert rows["accuracy"] != "identical" and "/qr/rmse_mm" in rows["accuracy"]
    assert rows["front_end"].startswith("largest relative difference") and "/cached_codes" in rows["front_end"]
