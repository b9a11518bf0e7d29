"""A session mutator for the fuzz suite (``test_fuzz_session.py``): one kind of change per entry.

Each ``Mutation`` changes a copy of a valid session in place and says what must happen:

- ``SAME``: the change is meaningless (CRLF, a byte-order mark, columns in another order, a
  continuous joint turned by whole turns, ...): the session must be accepted and read to the
  same poses, images and summary as the clean one;
- ``SAME_GEOMETRY``: a valid but unusual image form (JPEG colour, grey PNG colour): accepted,
  same poses, the pixels may differ;
- ``REFUSE``: a broken session: exit 2, one line naming one of ``files``, nothing written.

Parameters (which row, which value) are drawn with hypothesis (``draw``), so every example is
seeded and shrinks to a small counterexample.
"""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import yaml
from hypothesis import strategies as st

SAME = "same"
SAME_GEOMETRY = "same-geometry"
REFUSE = "refuse"

N_CAPTURES = 4  # the clean session's size (conftest.make_tiny_session)
CONTINUOUS_JOINTS = ("q1", "q4", "q5", "q6")  # JACO2, calib/jaco2_j2n6s300.yaml
RUNNING_AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0  # root reads files without read permission


@dataclass(frozen=True)
class Expect:
    outcome: str
    files: tuple[str, ...] = ()  # a refusal must name one of these (path fragments)


@dataclass(frozen=True)
class Mutation:
    name: str
    apply: Callable[[Path, Callable], Expect]  # (session folder, hypothesis draw) -> what must happen
    touches_images: bool = False  # the problem is found only when the images are opened (front-end)


# --------------------------------------------------------------------------- helpers


def _table(root: Path) -> tuple[list[str], list[list[str]]]:
    rows = list(csv.reader(io.StringIO((root / "captures.csv").read_text())))
    return rows[0], rows[1:]


def _write_table(root: Path, header: list[str], rows: list[list[str]], newline: str = "\n", quote_all: bool = False) -> None:
    out = io.StringIO()
    csv.writer(out, lineterminator=newline, quoting=csv.QUOTE_ALL if quote_all else csv.QUOTE_MINIMAL).writerows([header] + rows)
    (root / "captures.csv").write_bytes(out.getvalue().encode())


def _set_cell(root: Path, row: int, column: str, value: str) -> None:
    header, rows = _table(root)
    rows[row][header.index(column)] = value
    _write_table(root, header, rows)


def _yaml(root: Path) -> dict:
    return yaml.safe_load((root / "session.yaml").read_text())


def _write_yaml(root: Path, data: dict) -> None:
    (root / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))


def _image_rel(root: Path, row: int, kind: str) -> str:
    header, rows = _table(root)
    return rows[row][header.index(kind)]


def _row(draw) -> int:
    return draw(st.integers(0, N_CAPTURES - 1), label="row")


def _csv_files() -> tuple[str, ...]:
    return ("captures.csv",)


def _yaml_files() -> tuple[str, ...]:
    return ("session.yaml",)


# --------------------------------------------------------------------------- captures.csv cells

BAD_NUMBERS = st.sampled_from(["nan", "NaN", "inf", "-inf", "abc", "", "1e999", "0x10", "1,5"])
BAD_INTEGERS = st.sampled_from(["", "1.5", "abc", "nan", "1e3", "0x1", "9" * 5000])
BAD_POSITIONS = st.sampled_from(["412.3", "-503.9", "1e308", "3.5"])  # millimetres or beyond any reach
BAD_HAND_ANGLES = st.sampled_from(["63.0", "-400", "1e308", "90"])  # degrees: beyond two turns (4 pi)


def _bad_cell(column: str, values: st.SearchStrategy) -> Callable[[Path, Callable], Expect]:
    def apply(root: Path, draw) -> Expect:
        _set_cell(root, _row(draw), column, draw(values, label=column))
        return Expect(REFUSE, _csv_files())

    return apply


def _position_mm(root: Path, draw) -> Expect:
    _set_cell(root, _row(draw), draw(st.sampled_from(["x", "y", "z"]), label="column"), draw(BAD_POSITIONS, label="value"))
    return Expect(REFUSE, _csv_files())


def _duplicate_id(root: Path, draw) -> Expect:
    a = _row(draw)
    b = draw(st.integers(0, N_CAPTURES - 1).filter(lambda k: k != a), label="other row")
    header, rows = _table(root)
    rows[b][header.index("id")] = rows[a][header.index("id")]
    _write_table(root, header, rows)
    return Expect(REFUSE, _csv_files())


def _unknown_station(root: Path, draw) -> Expect:
    _set_cell(root, _row(draw), "station", draw(st.sampled_from(["7", "-1", "abc", "", "1.0"]), label="station"))
    return Expect(REFUSE, _csv_files())


def _time_backwards(root: Path, draw) -> Expect:
    row = draw(st.integers(1, N_CAPTURES - 1), label="row")
    header, rows = _table(root)
    previous = float(rows[row - 1][header.index("time")])
    _set_cell(root, row, "time", repr(previous - draw(st.floats(0.001, 100.0), label="step")))
    return Expect(REFUSE, _csv_files())


def _bad_image_path(kind: str) -> Callable[[Path, Callable], Expect]:
    def apply(root: Path, draw) -> Expect:
        value = draw(st.sampled_from(["", f"{kind}/nope.png", kind, f"{kind}/../../elsewhere.png"]), label="path")
        _set_cell(root, _row(draw), kind, value)
        return Expect(REFUSE, _csv_files())

    return apply


def _joint_degrees(root: Path, draw) -> Expect:
    """A row's joint angles written in degrees (the controller's SDK unit)."""
    row = _row(draw)
    header, rows = _table(root)
    for q in ("q1", "q2", "q3", "q4", "q5", "q6"):
        rows[row][header.index(q)] = repr(math.degrees(float(rows[row][header.index(q)])))
    _write_table(root, header, rows)
    return Expect(REFUSE, _csv_files())


def _joint_huge(root: Path, draw) -> Expect:
    _set_cell(root, _row(draw), draw(st.sampled_from(CONTINUOUS_JOINTS)), draw(st.sampled_from(["1e308", "-1e300", "1e12"]), label="q"))
    return Expect(REFUSE, _csv_files())


def _multi_turn(root: Path, draw) -> Expect:
    """A continuous joint reported after whole turns: the same pose."""
    row, joint = _row(draw), draw(st.sampled_from(CONTINUOUS_JOINTS), label="joint")
    turns = draw(st.integers(-40, 40).filter(lambda k: k != 0), label="turns")
    header, rows = _table(root)
    q = float(rows[row][header.index(joint)])
    rows[row][header.index(joint)] = repr(q + 2 * math.pi * turns)
    _write_table(root, header, rows)
    return Expect(SAME)


# --------------------------------------------------------------------------- captures.csv structure


def _crlf(root: Path, draw) -> Expect:
    header, rows = _table(root)
    _write_table(root, header, rows, newline="\r\n")
    return Expect(SAME)


def _bom(root: Path, draw) -> Expect:
    name = draw(st.sampled_from(["captures.csv", "session.yaml"]), label="file")
    (root / name).write_bytes(b"\xef\xbb\xbf" + (root / name).read_bytes())
    return Expect(SAME)


def _permute_columns(root: Path, draw) -> Expect:
    header, rows = _table(root)
    order = draw(st.permutations(range(len(header))), label="order")
    _write_table(root, [header[k] for k in order], [[r[k] for k in order] for r in rows])
    return Expect(SAME)


def _extra_column(root: Path, draw) -> Expect:
    header, rows = _table(root)
    name = draw(st.sampled_from(["exposure_us", "operator note", "q7", "temperature_c"]), label="column")
    at = draw(st.integers(0, len(header)), label="position")
    values = draw(st.lists(st.text(st.characters(codec="utf-8", exclude_characters="\r\n\x00"), max_size=8),
                           min_size=len(rows), max_size=len(rows)), label="values")
    header.insert(at, name)
    for r, v in zip(rows, values):
        r.insert(at, v)
    _write_table(root, header, rows)
    return Expect(SAME)


def _blank_lines_and_spaces(root: Path, draw) -> Expect:
    header, rows = _table(root)
    lines = [",".join(header)]
    for r in rows:
        pad = draw(st.sampled_from(["", " ", "  "]), label="pad")
        lines.append(",".join(f"{pad}{v}{pad}" for v in r))
        if draw(st.booleans(), label="blank line"):
            lines.append("")
    text = "\n".join(lines) + ("\n" if draw(st.booleans(), label="final newline") else "")
    (root / "captures.csv").write_text(text)
    return Expect(SAME)


def _quote_all(root: Path, draw) -> Expect:
    header, rows = _table(root)
    _write_table(root, header, rows, quote_all=True)
    return Expect(SAME)


def _duplicated_header_line(root: Path, draw) -> Expect:
    header, rows = _table(root)
    rows.insert(draw(st.integers(0, len(rows)), label="at"), list(header))
    _write_table(root, header, rows)
    return Expect(REFUSE, _csv_files())


def _duplicated_header_column(root: Path, draw) -> Expect:
    header, rows = _table(root)
    k = draw(st.integers(0, len(header) - 1), label="column")
    header.append(header[k])
    for r in rows:
        r.append(r[k])
    _write_table(root, header, rows)
    return Expect(REFUSE, _csv_files())


def _missing_column(root: Path, draw) -> Expect:
    header, rows = _table(root)
    required = ["id", "station", "time", "color", "depth", "x", "y", "z", "rx", "ry", "rz", "q3"]
    k = header.index(draw(st.sampled_from(required), label="column"))
    _write_table(root, header[:k] + header[k + 1:], [r[:k] + r[k + 1:] for r in rows])
    return Expect(REFUSE, _csv_files())


def _field_count(root: Path, draw) -> Expect:
    header, rows = _table(root)
    row = _row(draw)
    if draw(st.booleans(), label="drop"):
        rows[row].pop()
    else:
        rows[row].append("1.0")
    _write_table(root, header, rows)
    return Expect(REFUSE, _csv_files())


def _truncated_csv(root: Path, draw) -> Expect:
    data = (root / "captures.csv").read_bytes()
    first_row_end = data.index(b"\n") + 1
    cut = draw(st.integers(0, first_row_end + 5), label="cut")  # nothing, half a header, or a cut first row
    (root / "captures.csv").write_bytes(data[:cut])
    return Expect(REFUSE, _csv_files())


def _non_utf8(root: Path, draw) -> Expect:
    name = draw(st.sampled_from(["captures.csv", "session.yaml"]), label="file")
    data = bytearray((root / name).read_bytes())
    at = draw(st.integers(0, len(data) - 1), label="offset")
    data[at:at] = draw(st.sampled_from([b"\xff", b"\xc3\x28", b"\xe9t\xe9"]), label="bytes")
    (root / name).write_bytes(bytes(data))
    return Expect(REFUSE, (name,))


def _nul_byte(root: Path, draw) -> Expect:
    data = bytearray((root / "captures.csv").read_bytes())
    at = draw(st.integers(data.index(b"\n") + 1, len(data) - 2), label="offset")
    data[at:at] = b"\x00"
    (root / "captures.csv").write_bytes(bytes(data))
    return Expect(REFUSE, _csv_files())


def _empty_file(root: Path, draw) -> Expect:
    name = draw(st.sampled_from(["captures.csv", "session.yaml"]), label="file")
    (root / name).write_bytes(draw(st.sampled_from([b"", b"\n", b"   \n\n"]), label="content"))
    return Expect(REFUSE, (name,))


def _header_only(root: Path, draw) -> Expect:
    header, _ = _table(root)
    _write_table(root, header, [])
    return Expect(REFUSE, _csv_files())


# --------------------------------------------------------------------------- session.yaml


def _yaml_edit(fn: Callable[[dict, Callable], None], outcome: str = REFUSE) -> Callable[[Path, Callable], Expect]:
    def apply(root: Path, draw) -> Expect:
        data = _yaml(root)
        fn(data, draw)
        _write_yaml(root, data)
        return Expect(outcome, _yaml_files() if outcome == REFUSE else ())

    return apply


BAD_YAML_NUMBERS = st.sampled_from([".nan", ".inf", "-.inf", "abc", "[1, 2]", "null", "true", "'12'"])


def _yaml_value(draw, values=BAD_YAML_NUMBERS):
    return yaml.safe_load(draw(values, label="value"))


def _camera_bad(key: str, extra: tuple = ()) -> Callable[[dict, Callable], None]:
    def fn(data: dict, draw) -> None:
        choice = draw(st.sampled_from(["missing", "value"] + list(extra)), label="how")
        if choice == "missing":
            data["camera"].pop(key)
        elif choice == "value":
            data["camera"][key] = _yaml_value(draw)
        else:
            data["camera"][key] = choice
    return fn


def _format(data: dict, draw) -> None:
    how = draw(st.sampled_from(["missing", "posegraph-map/session@2", "session@1", "", 1]), label="format")
    if how == "missing":
        data.pop("format")
    else:
        data["format"] = how


def _name(data: dict, draw) -> None:
    how = draw(st.sampled_from(["missing", "text", "number"]), label="how")
    if how == "missing":
        data.pop("name")
    elif how == "text":
        data["name"] = draw(st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=20), label="name")
    else:
        data["name"] = 12345


def _distortion(data: dict, draw) -> None:
    data["camera"]["distortion"] = draw(st.sampled_from([[0.0] * 4, [0.0] * 6, "none", [0, 0, 0, 0, float("nan")], [[0.0] * 5]]))


def _distortion_same(data: dict, draw) -> None:
    if draw(st.booleans(), label="omit"):
        data["camera"].pop("distortion", None)  # optional, default zeros
    else:
        data["camera"]["distortion"] = [0, 0, 0, 0, 0]  # integers for the same zeros


def _arm_model(data: dict, draw) -> None:
    data["arm"]["model"] = draw(st.sampled_from(["kinova-j9", "no_such_arm.yaml", "", "calib", "kinova-j2n6s300\x00"]), label="model")


def _arm_orientation(data: dict, draw) -> None:
    how = draw(st.sampled_from(["missing", "euler-zyz", "KINOVA-EULER-XYZ", 3]), label="orientation")
    if how == "missing":
        data["arm"].pop("orientation")
    else:
        data["arm"]["orientation"] = how


def _hand_eye_translation(data: dict, draw) -> None:
    data["hand_eye"]["translation"] = draw(st.sampled_from([[0.0, 0.055], [float("nan"), 0.0, 0.0], "0 0 0", [0.0, "a", 0.0], None]))


def _bad_rotation(draw) -> object:
    how = draw(st.sampled_from(["scaled", "reflection", "2x3", "skew", "nan"]), label="rotation")
    if how == "scaled":
        return (np.eye(3) * draw(st.sampled_from([1.01, 0.5, 2.0, -1.0]))).tolist()
    if how == "reflection":
        return np.diag([-1.0, -1.0, -1.0]).tolist()
    if how == "2x3":
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    if how == "skew":
        return [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    return [[float("nan"), 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _hand_eye_rotation(data: dict, draw) -> None:
    data["hand_eye"]["rotation"] = _bad_rotation(draw)


def _station_k(data: dict, draw) -> dict:
    return data["stations"][draw(st.integers(0, len(data["stations"]) - 1), label="station")]


def _station_id(data: dict, draw) -> None:
    how = draw(st.sampled_from(["string", "float", "duplicate", "missing", "bool"]), label="how")
    s = _station_k(data, draw)
    if how == "missing":
        s.pop("id")
    elif how == "duplicate":
        others = [o["id"] for o in data["stations"] if o is not s]
        s["id"] = others[0]
    else:
        s["id"] = {"string": "zero", "float": 1.5, "bool": True}[how]


def _station_translation(data: dict, draw) -> None:
    _station_k(data, draw)["translation"] = draw(st.sampled_from([[1.2, 0.0], [float("inf"), 0.0, 0.0], "1.2 0 0", None]))


def _station_rotation(data: dict, draw) -> None:
    _station_k(data, draw)["rotation"] = _bad_rotation(draw)


def _station_sigma(data: dict, draw) -> None:
    key = draw(st.sampled_from(["sigma_translation", "sigma_rotation"]), label="key")
    _station_k(data, draw)[key] = draw(st.sampled_from([-0.01, float("nan"), "small", [0.1]]), label="value")


def _no_fixed_station(data: dict, draw) -> None:
    for s in data["stations"]:
        s["sigma_translation"] = max(float(s.get("sigma_translation", 0.0)), 0.01)


def _stations_shape(data: dict, draw) -> None:
    data["stations"] = draw(st.sampled_from([[], {}, "0", None]), label="stations")


def _misspelt_key(data: dict, draw) -> None:
    section = draw(st.sampled_from(["top", "camera", "arm", "hand_eye", "station"]), label="where")
    node = {"top": data, "camera": data["camera"], "arm": data["arm"], "hand_eye": data["hand_eye"], "station": data["stations"][0]}[section]
    key = draw(st.sampled_from([k for k in node if len(str(k)) > 3]), label="key")
    value = node.pop(key)
    node[str(key)[:-1] + str(key)[-1] * 2] = value  # 'camera' -> 'cameraa'


def _unknown_key(data: dict, draw) -> None:
    data[draw(st.sampled_from(["operator", "recorded_on", "notes"]), label="key")] = draw(st.text(max_size=10), label="value")


def _yaml_tag(root: Path, draw) -> Expect:
    text = (root / "session.yaml").read_text()
    tag = draw(st.sampled_from(["!!python/object/apply:os.getcwd []", "!!binary aGVsbG8=", "!custom 3", "!!python/name:os.system"]))
    (root / "session.yaml").write_text(text.replace("name: ", f"name: {tag}\nignored: ", 1) if "!!binary" not in tag
                                       else text.replace("fx: ", f"fx: {tag}\nignored_fx: ", 1))
    return Expect(REFUSE, _yaml_files())


def _yaml_syntax(root: Path, draw) -> Expect:
    text = (root / "session.yaml").read_text()
    broken = draw(st.sampled_from([("fy: ", "fy: [1"), ("camera:", "camera: : :"), ("  width:", "\twidth:"), ("stations:", "stations: {")]))
    (root / "session.yaml").write_text(text.replace(*broken, 1))
    return Expect(REFUSE, _yaml_files())


def _yaml_restyled(root: Path, draw) -> Expect:
    """The same data in another YAML style (flow style, CRLF, explicit document markers)."""
    data = _yaml(root)
    text = yaml.safe_dump(data, default_flow_style=draw(st.booleans(), label="flow"), sort_keys=draw(st.booleans(), label="sorted"))
    if draw(st.booleans(), label="markers"):
        text = "%YAML 1.1\n---\n" + text + "...\n"
    if draw(st.booleans(), label="crlf"):
        text = text.replace("\n", "\r\n")
    (root / "session.yaml").write_bytes(text.encode())
    return Expect(SAME)


def _width_mismatch(root: Path, draw) -> Expect:
    data = _yaml(root)
    key = draw(st.sampled_from(["width", "height"]), label="key")
    data["camera"][key] = data["camera"][key] + draw(st.sampled_from([-1, 1, 100]), label="delta")
    _write_yaml(root, data)
    return Expect(REFUSE, ("session.yaml", "color/", "depth/"))


# --------------------------------------------------------------------------- images


def _write(root: Path, rel: str, image: np.ndarray, ext: str = ".png", params: tuple = ()) -> None:
    ok, buf = cv2.imencode(ext, image, list(params))
    assert ok
    (root / rel).write_bytes(buf.tobytes())


def _clean_color_bgr(root: Path, rel: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer((root / rel).read_bytes(), np.uint8), cv2.IMREAD_COLOR)


def _clean_depth(root: Path, rel: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer((root / rel).read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)


def _truncated_image(root: Path, draw) -> Expect:
    kind = draw(st.sampled_from(["color", "depth"]), label="kind")
    rel = _image_rel(root, _row(draw), kind)
    data = (root / rel).read_bytes()
    (root / rel).write_bytes(data[: draw(st.integers(0, len(data) - 13), label="keep")])  # at least the IEND chunk goes
    return Expect(REFUSE, (rel,))


def _not_an_image(root: Path, draw) -> Expect:
    kind = draw(st.sampled_from(["color", "depth"]), label="kind")
    rel = _image_rel(root, _row(draw), kind)
    (root / rel).write_bytes(draw(st.sampled_from([b"not a png", b"\x89PNG\r\n\x1a\n", b"GIF89a", b"\x00" * 64]), label="bytes"))
    return Expect(REFUSE, (rel,))


def _colour_16_bit(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "color")
    bgr = _clean_color_bgr(root, rel).astype(np.uint16) * 257
    _write(root, rel, bgr if draw(st.booleans(), label="rgb") else bgr[:, :, 0])
    return Expect(REFUSE, (rel,))


def _colour_wrong_size(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "color")
    bgr = _clean_color_bgr(root, rel)
    dh, dw = draw(st.sampled_from([(0, -1), (-1, 0), (-12, -16), (1, 0)]), label="delta")
    h, w = bgr.shape[0] + dh, bgr.shape[1] + dw
    _write(root, rel, cv2.resize(bgr, (w, h), interpolation=cv2.INTER_NEAREST))
    return Expect(REFUSE, (rel,))


def _colour_grey_png(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "color")
    bgr = _clean_color_bgr(root, rel)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if draw(st.booleans(), label="plain"):
        _write(root, rel, grey)
    else:  # grey + alpha (cv2 does not write two channels; PIL does)
        from PIL import Image

        Image.fromarray(np.dstack([grey, np.full_like(grey, 255)]), mode="LA").save(root / rel, format="PNG")
    return Expect(SAME_GEOMETRY)


def _colour_jpeg(root: Path, draw) -> Expect:
    """A colour image stored as JPEG (captures.csv names the .jpg): the spec allows PNG or JPEG."""
    row = _row(draw)
    rel = _image_rel(root, row, "color")
    bgr = _clean_color_bgr(root, rel)
    new_rel = str(Path(rel).with_suffix(draw(st.sampled_from([".jpg", ".jpeg", ".JPG"]), label="suffix")))
    _write(root, new_rel, bgr, ".jpg", (cv2.IMWRITE_JPEG_QUALITY, draw(st.integers(60, 100), label="quality")))
    (root / rel).unlink()
    _set_cell(root, row, "color", new_rel)
    return Expect(SAME_GEOMETRY)


def _colour_rgba_opaque(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "color")
    bgr = _clean_color_bgr(root, rel)
    _write(root, rel, np.dstack([bgr, np.full(bgr.shape[:2], 255, np.uint8)]))
    return Expect(SAME)


def _png_recompressed(root: Path, draw) -> Expect:
    """The same pixels in a PNG written with another compression level: the same session."""
    kind = draw(st.sampled_from(["color", "depth"]), label="kind")
    rel = _image_rel(root, _row(draw), kind)
    image = _clean_color_bgr(root, rel) if kind == "color" else _clean_depth(root, rel)
    _write(root, rel, image, ".png", (cv2.IMWRITE_PNG_COMPRESSION, draw(st.integers(0, 9), label="level")))
    return Expect(SAME)


def _depth_8_bit(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "depth")
    depth = _clean_depth(root, rel)
    how = draw(st.sampled_from(["png8", "jpeg"]), label="how")
    image = np.clip(depth // 8, 0, 255).astype(np.uint8)
    _write(root, rel, image, ".png" if how == "png8" else ".jpg")
    return Expect(REFUSE, (rel,))


def _depth_channels(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "depth")
    depth = _clean_depth(root, rel)
    channels = draw(st.sampled_from([2, 3, 4]), label="channels")
    if channels == 2:
        # 16-bit grey + alpha is not something cv2 writes; write it as 4 channels with equal planes instead
        image = np.dstack([depth] * 4)
    else:
        image = np.dstack([depth] * channels)
    _write(root, rel, image)
    return Expect(REFUSE, (rel,))


def _depth_wrong_size(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "depth")
    depth = _clean_depth(root, rel)
    h, w = draw(st.sampled_from([(depth.shape[0] // 2, depth.shape[1] // 2), (depth.shape[0], depth.shape[1] + 1)]), label="size")
    _write(root, rel, cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST))
    return Expect(REFUSE, (rel,))


def _depth_float(root: Path, draw) -> Expect:
    rel = _image_rel(root, _row(draw), "depth")
    depth = _clean_depth(root, rel).astype(np.float32) / 1000.0
    ok, buf = cv2.imencode(".tiff", depth)
    assert ok
    (root / rel).write_bytes(buf.tobytes())  # a float TIFF under the .png name
    return Expect(REFUSE, (rel,))


# --------------------------------------------------------------------------- file system


def _dir_instead_of_file(root: Path, draw) -> Expect:
    target = draw(st.sampled_from(["session.yaml", "captures.csv", "color", "depth"]), label="what")
    rel = target if target.endswith((".yaml", ".csv")) else _image_rel(root, _row(draw), target)
    (root / rel).unlink()
    (root / rel).mkdir()
    return Expect(REFUSE, (rel,) if "/" not in rel else ("captures.csv", rel))


def _missing_file(root: Path, draw) -> Expect:
    target = draw(st.sampled_from(["session.yaml", "captures.csv", "color", "depth"]), label="what")
    rel = target if target.endswith((".yaml", ".csv")) else _image_rel(root, _row(draw), target)
    (root / rel).unlink()
    return Expect(REFUSE, (rel,) if "/" not in rel else ("captures.csv", rel))


def _no_read_permission(root: Path, draw) -> Expect:
    target = draw(st.sampled_from(["session.yaml", "captures.csv", "color", "depth"]), label="what")
    rel = target if target.endswith((".yaml", ".csv")) else _image_rel(root, _row(draw), target)
    os.chmod(root / rel, 0)
    if RUNNING_AS_ROOT:
        return Expect(SAME)  # root reads it anyway: the same session
    return Expect(REFUSE, (rel,))


def _symlink_loop(root: Path, draw) -> Expect:
    target = draw(st.sampled_from(["session.yaml", "captures.csv", "color", "depth"]), label="what")
    rel = target if target.endswith((".yaml", ".csv")) else _image_rel(root, _row(draw), target)
    (root / rel).unlink()
    if draw(st.booleans(), label="self"):
        os.symlink(Path(rel).name, root / rel)  # a link to itself
    else:
        os.symlink(Path(rel).name + ".b", root / rel)
        os.symlink(Path(rel).name, root / (rel + ".b"))
    return Expect(REFUSE, (rel,) if "/" not in rel else ("captures.csv", rel))


def _symlink_valid(root: Path, draw) -> Expect:
    """An image that is a symlink to the same bytes elsewhere in the session: the same session."""
    kind = draw(st.sampled_from(["color", "depth"]), label="kind")
    rel = _image_rel(root, _row(draw), kind)
    moved = root / "store" / rel.replace("/", "_")
    moved.parent.mkdir(exist_ok=True)
    shutil.move(root / rel, moved)
    os.symlink(os.path.relpath(moved, (root / rel).parent), root / rel)
    return Expect(SAME)


def _session_is_a_file(root: Path, draw) -> Expect:
    """SESSION itself replaced by a file (the mutant folder keeps a marker so the test can restore nothing)."""
    for p in sorted(root.rglob("*"), reverse=True):
        p.unlink() if p.is_file() or p.is_symlink() else p.rmdir()
    root.rmdir()
    root.write_text("not a folder")
    return Expect(REFUSE, (root.name,))


# --------------------------------------------------------------------------- the catalogue

MUTATIONS: list[Mutation] = [
    # captures.csv: every column
    Mutation("csv-id", _bad_cell("id", BAD_INTEGERS)),
    Mutation("csv-id-duplicate", _duplicate_id),
    Mutation("csv-station", _unknown_station),
    Mutation("csv-time", _bad_cell("time", BAD_NUMBERS)),
    Mutation("csv-time-backwards", _time_backwards),
    Mutation("csv-color-path", _bad_image_path("color")),
    Mutation("csv-depth-path", _bad_image_path("depth")),
    *[Mutation(f"csv-{c}", _bad_cell(c, BAD_NUMBERS)) for c in ("x", "y", "z", "rx", "ry", "rz")],
    Mutation("csv-position-mm", _position_mm),
    Mutation("csv-hand-angle-degrees", _bad_cell("ry", BAD_HAND_ANGLES)),
    *[Mutation(f"csv-{q}", _bad_cell(q, BAD_NUMBERS)) for q in ("q1", "q2", "q3", "q4", "q5", "q6")],
    Mutation("csv-joints-degrees", _joint_degrees),
    Mutation("csv-joint-huge", _joint_huge),
    Mutation("csv-multi-turn-joint", _multi_turn),
    # captures.csv: structure and encoding
    Mutation("csv-crlf", _crlf),
    Mutation("bom", _bom),
    Mutation("csv-permuted-columns", _permute_columns),
    Mutation("csv-unknown-extra-column", _extra_column),
    Mutation("csv-blank-lines-and-spaces", _blank_lines_and_spaces),
    Mutation("csv-quoted", _quote_all),
    Mutation("csv-duplicated-header-line", _duplicated_header_line),
    Mutation("csv-duplicated-header-column", _duplicated_header_column),
    Mutation("csv-missing-column", _missing_column),
    Mutation("csv-field-count", _field_count),
    Mutation("csv-truncated", _truncated_csv),
    Mutation("csv-header-only", _header_only),
    Mutation("csv-nul-byte", _nul_byte),
    Mutation("non-utf8-bytes", _non_utf8),
    Mutation("empty-file", _empty_file),
    # session.yaml: every key
    Mutation("yaml-format", _yaml_edit(_format)),
    Mutation("yaml-name", _yaml_edit(_name, SAME)),
    *[Mutation(f"yaml-camera-{k}", _yaml_edit(_camera_bad(k, extra)))
      for k, extra in (("width", (0, -32, 32.5)), ("height", (0, 24.5)), ("fx", (0, -23.04)), ("fy", (0, -1.0)),
                       ("cx", ()), ("cy", ()), ("depth_scale", (0, -0.001, 1.0)))],
    Mutation("yaml-camera-size-vs-images", _width_mismatch, touches_images=True),
    Mutation("yaml-camera-distortion", _yaml_edit(_distortion)),
    Mutation("yaml-camera-distortion-same", _yaml_edit(_distortion_same, SAME)),
    Mutation("yaml-arm-model", _yaml_edit(_arm_model)),
    Mutation("yaml-arm-orientation", _yaml_edit(_arm_orientation)),
    Mutation("yaml-hand-eye-translation", _yaml_edit(_hand_eye_translation)),
    Mutation("yaml-hand-eye-rotation", _yaml_edit(_hand_eye_rotation)),
    Mutation("yaml-station-id", _yaml_edit(_station_id)),
    Mutation("yaml-station-translation", _yaml_edit(_station_translation)),
    Mutation("yaml-station-rotation", _yaml_edit(_station_rotation)),
    Mutation("yaml-station-sigma", _yaml_edit(_station_sigma)),
    Mutation("yaml-no-fixed-station", _yaml_edit(_no_fixed_station)),
    Mutation("yaml-stations-shape", _yaml_edit(_stations_shape)),
    Mutation("yaml-misspelt-key", _yaml_edit(_misspelt_key)),
    Mutation("yaml-unknown-key", _yaml_edit(_unknown_key, SAME)),
    Mutation("yaml-tag", _yaml_tag),
    Mutation("yaml-syntax", _yaml_syntax),
    Mutation("yaml-restyled", _yaml_restyled),
    # images: every kind and bit depth
    Mutation("image-truncated", _truncated_image, touches_images=True),
    Mutation("image-not-an-image", _not_an_image, touches_images=True),
    Mutation("colour-16-bit", _colour_16_bit, touches_images=True),
    Mutation("colour-wrong-size", _colour_wrong_size, touches_images=True),
    Mutation("colour-grey-png", _colour_grey_png, touches_images=True),
    Mutation("colour-jpeg", _colour_jpeg, touches_images=True),
    Mutation("colour-rgba-opaque", _colour_rgba_opaque, touches_images=True),
    Mutation("png-recompressed", _png_recompressed, touches_images=True),
    Mutation("depth-8-bit", _depth_8_bit, touches_images=True),
    Mutation("depth-channels", _depth_channels, touches_images=True),
    Mutation("depth-wrong-size", _depth_wrong_size, touches_images=True),
    Mutation("depth-float-tiff", _depth_float, touches_images=True),
    # the file system
    Mutation("fs-folder-instead-of-file", _dir_instead_of_file),
    Mutation("fs-missing-file", _missing_file),
    Mutation("fs-no-read-permission", _no_read_permission),
    Mutation("fs-symlink-loop", _symlink_loop),
    Mutation("fs-symlink-valid", _symlink_valid),
    Mutation("fs-session-is-a-file", _session_is_a_file),
]
