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
