"""Calibration targets: what they are, where their corners lie, how they are written down.

A target is given on the command line as one string:

* ``chessboard:COLSxROWS:SQUARE_M``: COLS x ROWS *inner* corners (OpenCV's pattern size),
  squares SQUARE_M metres wide, e.g. ``chessboard:9x6:0.0236``;
* ``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]``: a ChArUco board of COLS x ROWS *squares*
  (OpenCV's ``CharucoBoard`` size), markers MARKER_M wide, ArUco dictionary DICT (default
  ``DICT_6X6_250``), e.g. ``charuco:7x5:0.04:0.03:DICT_4X4_50``;
* ``apriltag:COLSxROWS:TAG_M:GAP_M[:FAMILY[:FIRST_ID]]``: a grid of AprilTags, TAG_M the side
  of each tag's black square, GAP_M between neighbouring tags, family ``36h11`` (default),
  ids FIRST_ID (default 0) onwards row by row, e.g. ``apriltag:1x1:0.048:0:36h11:10`` for
  ViSP's single tag 10.

Board frame: origin at the first corner (chessboard, ChArUco: the first inner corner; AprilTag
grid: the top-left corner of the first tag), x along the first row, y along the first column,
z = x cross y, into the board for a board seen from its printed side. Each corner has an
integer id: its index (chessboard, ChArUco) or ``4 * tag_id + k`` with k = 0..3 the tag's
corners top-left, top-right, bottom-right, bottom-left (OpenCV's ArUco order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from posegraph_map.errors import InputError

TargetKind = Literal["chessboard", "charuco", "apriltag"]
TARGET_KINDS: tuple[str, ...] = ("chessboard", "charuco", "apriltag")
DEFAULT_CHARUCO_DICT = "DICT_6X6_250"
DEFAULT_APRILTAG_FAMILY = "36h11"
APRILTAG_FAMILIES = ("16h5", "25h9", "36h10", "36h11")
MAX_SQUARE_M = 1.0  # a board square over 1 m says the number is in millimetres
TARGET_HELP = (
    "chessboard:COLSxROWS:SQUARE_M (inner corners) | charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] (squares) | "
    "apriltag:COLSxROWS:TAG_M:GAP_M[:FAMILY[:FIRST_ID]]"
)


@dataclass(frozen=True)
class BoardTarget:
    """A calibration board of known geometry (lengths in metres)."""

    kind: TargetKind
    cols: int
    rows: int
    square_m: float  # chessboard/ChArUco square side; AprilTag: the tag's black square side
    marker_m: float = 0.0  # ChArUco marker side
    gap_m: float = 0.0  # AprilTag grid: gap between neighbouring tags
    dictionary: str = ""  # ChArUco: OpenCV ArUco dictionary name; AprilTag: family such as 36h11
    first_id: int = 0  # AprilTag grid: id of the first tag

    # -- text forms -----------------------------------------------------------------------
    @property
    def spec(self) -> str:
        """The command-line string this target was (or could have been) parsed from."""
        size = f"{self.cols}x{self.rows}"
        if self.kind == "chessboard":
            return f"chessboard:{size}:{self.square_m!r}"
        if self.kind == "charuco":
            return f"charuco:{size}:{self.square_m!r}:{self.marker_m!r}:{self.dictionary}"
        return f"apriltag:{size}:{self.square_m!r}:{self.gap_m!r}:{self.dictionary}:{self.first_id}"

    def to_yaml(self) -> dict:
        """The ``calibration_target`` entry of session.yaml."""
        data: dict = {"type": self.kind, "cols": self.cols, "rows": self.rows}
        if self.kind == "apriltag":
            data.update(tag_m=self.square_m, gap_m=self.gap_m, family=self.dictionary, first_id=self.first_id)
        else:
            data["square_m"] = self.square_m
        if self.kind == "charuco":
            data.update(marker_m=self.marker_m, dictionary=self.dictionary)
        return data

    # -- geometry -------------------------------------------------------------------------
    @property
    def symmetric(self) -> bool:
        """True when the detector cannot tell the board from itself turned half a turn (a chessboard)."""
        return self.kind == "chessboard"

    def corner_points(self) -> dict[int, np.ndarray]:
        """Corner id -> its 3D position in the board frame (metres, z = 0)."""
        if self.kind == "chessboard":
            return {j * self.cols + i: np.array([i * self.square_m, j * self.square_m, 0.0]) for j in range(self.rows) for i in range(self.cols)}
        if self.kind == "charuco":
            # OpenCV's ChArUco inner corners: (cols-1) x (rows-1), row by row, the first one square in
            n = self.cols - 1
            return {j * n + i: np.array([(i + 1) * self.square_m, (j + 1) * self.square_m, 0.0]) for j in range(self.rows - 1) for i in range(n)}
        out: dict[int, np.ndarray] = {}
        pitch = self.square_m + self.gap_m
        s = self.square_m
        for r in range(self.rows):
            for c in range(self.cols):
                tag = self.first_id + r * self.cols + c
                x0, y0 = c * pitch, r * pitch
                for k, (dx, dy) in enumerate(((0, 0), (s, 0), (s, s), (0, s))):
                    out[4 * tag + k] = np.array([x0 + dx, y0 + dy, 0.0])
        return out

    def half_turn(self) -> np.ndarray:
        """T_board_board' for the same chessboard read from its opposite corner (ids reversed)."""
        cx, cy = (self.cols - 1) * self.square_m, (self.rows - 1) * self.square_m
        T = np.eye(4)
        T[:2, :2] = -np.eye(2)
        T[:2, 3] = [cx, cy]
        return T


def _bad(text: str, problem: str) -> InputError:
    return InputError(None, f"target {text!r}: {problem} (expected {TARGET_HELP})", "--target")


def _size(text: str, part: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in part.lower().split("x"))
    except ValueError:
        raise _bad(text, f"size {part!r} is not COLSxROWS") from None
    if cols < 1 or rows < 1:
        raise _bad(text, f"size {part!r} must be positive")
    return cols, rows


def _length(text: str, part: str, name: str, allow_zero: bool = False) -> float:
    try:
        value = float(part)
    except ValueError:
        raise _bad(text, f"{name} {part!r} is not a number") from None
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise _bad(text, f"{name} {part!r} must be a positive length in metres")
    if value > MAX_SQUARE_M:
        raise _bad(text, f"{name} {value} m is implausible: are these millimetres? (metres wanted)")
    return value


def parse_target(text: str) -> BoardTarget:
    """Parse ``chessboard:9x6:0.0236`` and friends; raises InputError naming the problem."""
    parts = text.strip().split(":")
    kind = parts[0].lower()
    if kind not in TARGET_KINDS:
        raise _bad(text, f"unknown target type {parts[0]!r}")
    if kind == "chessboard":
        if len(parts) != 3:
            raise _bad(text, "a chessboard needs COLSxROWS and SQUARE_M")
        cols, rows = _size(text, parts[1])
        if cols < 2 or rows < 2:
            raise _bad(text, "a chessboard needs at least 2x2 inner corners")
        return BoardTarget("chessboard", cols, rows, _length(text, parts[2], "square"))
    if kind == "charuco":
        if len(parts) not in (4, 5):
            raise _bad(text, "a ChArUco board needs COLSxROWS, SQUARE_M and MARKER_M")
        cols, rows = _size(text, parts[1])
        square, marker = _length(text, parts[2], "square"), _length(text, parts[3], "marker")
        if marker >= square:
            raise _bad(text, "the marker must be smaller than the square")
        dictionary = parts[4] if len(parts) == 5 else DEFAULT_CHARUCO_DICT
        _aruco_dictionary_id(text, dictionary)
        return BoardTarget("charuco", cols, rows, square, marker_m=marker, dictionary=dictionary)
    if len(parts) not in (4, 5, 6):
        raise _bad(text, "an AprilTag grid needs COLSxROWS, TAG_M and GAP_M")
    cols, rows = _size(text, parts[1])
    family = parts[4] if len(parts) >= 5 else DEFAULT_APRILTAG_FAMILY
    if family not in APRILTAG_FAMILIES:
        raise _bad(text, f"unknown AprilTag family {family!r} (use one of {', '.join(APRILTAG_FAMILIES)})")
    try:
        first_id = int(parts[5]) if len(parts) == 6 else 0
    except ValueError:
        raise _bad(text, f"first id {parts[5]!r} is not an integer") from None
    return BoardTarget(
        "apriltag", cols, rows, _length(text, parts[2], "tag size"), gap_m=_length(text, parts[3], "gap", allow_zero=True),
        dictionary=family, first_id=first_id,
    )


def _aruco_dictionary_id(text: str, name: str) -> int:
    import cv2

    value = getattr(cv2.aruco, name, None)
    if not name.startswith("DICT_") or not isinstance(value, int):
        raise _bad(text, f"unknown ArUco dictionary {name!r} (an OpenCV name such as DICT_4X4_50)")
    return value


def target_from_yaml(path, value) -> BoardTarget:
    """Read session.yaml's ``calibration_target`` (the dict ``BoardTarget.to_yaml`` writes)."""
    if not isinstance(value, dict) or value.get("type") not in TARGET_KINDS:
        raise InputError(path, f"must be a mapping with type one of {', '.join(TARGET_KINDS)}", "calibration_target")
    try:
        kind = value["type"]
        size = f"{int(value['cols'])}x{int(value['rows'])}"
        if kind == "chessboard":
            return parse_target(f"chessboard:{size}:{value['square_m']}")
        if kind == "charuco":
            return parse_target(f"charuco:{size}:{value['square_m']}:{value['marker_m']}:{value.get('dictionary', DEFAULT_CHARUCO_DICT)}")
        return parse_target(
            f"apriltag:{size}:{value['tag_m']}:{value.get('gap_m', 0.0)}:{value.get('family', DEFAULT_APRILTAG_FAMILY)}:{int(value.get('first_id', 0))}"
        )
    except KeyError as err:
        raise InputError(path, f"missing key {err.args[0]!r}", "calibration_target") from None
    except (TypeError, ValueError) as err:
        raise InputError(path, f"malformed ({err})", "calibration_target") from None
    except InputError as err:
        raise InputError(path, err.problem, "calibration_target") from None
