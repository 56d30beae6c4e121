"""The CSV reader (``dlojax._csvfile``) against files written by hand: layouts, delimiters,
units, column mapping, line numbers and the errors' line and column names."""

import numpy as np
import pytest

from dlojax import _csvfile, io


def _write(tmp_path, text, name="rec.csv"):
    path = tmp_path / name
    path.write_bytes(text.encode())  # bytes: the line endings are exactly as written
    return path


def _expected_long(rows):
    """Truth for a long-form file built row by row: frame -> detections in file order.

    ``rows``: (frame, (x, y, z), line) in file order. Returns points, frames, lines.
    """
    first = min(r[0] for r in rows)
    last = max(r[0] for r in rows)
    per = {f: [] for f in range(first, last + 1)}
    for f, xyz, line in rows:
        per[f].append((xyz, line))
    m = max(len(v) for v in per.values())
    points = np.full((last - first + 1, m, 3), np.nan)
    lines = np.full((last - first + 1, m), -1)
    for f, dets in per.items():
        for k, (xyz, line) in enumerate(dets):
            points[f - first, k] = xyz
            lines[f - first, k] = line
    return points, np.arange(first, last + 1), lines


# --------------------------------------------------------------------------- long form


def test_long_form_shuffled_rows_with_comments_and_blank_lines(tmp_path):
    rng = np.random.default_rng(1)
    frames = [7, 7, 7, 8, 10, 10, 12, 12, 12, 12]  # frames 9 and 11 have no rows
    xyz = rng.normal(size=(len(frames), 3))
    order = rng.permutation(len(frames))
    text = "# exported by tracker 3.1\n#\n\nquality,Z,frame,X,Y\n"  # header on line 4
    line, rows = 4, []
    for k, i in enumerate(order):
        if k == 3:
            text += "\n"  # a blank line inside the data still counts as a line
            line += 1
        line += 1
        x, y, z = xyz[i].tolist()  # Python floats: repr gives back the exact number
        text += f"0.9,{z!r},{frames[i]},{x!r},{y!r}\n"
        rows.append((frames[i], xyz[i], line))
    r = _csvfile.read_points(_write(tmp_path, text))
    points, fr, lines = _expected_long(rows)
    np.testing.assert_array_equal(r.frames, fr)
    np.testing.assert_array_equal(r.points, points)
    np.testing.assert_array_equal(r.lines, lines)
    assert r.points.dtype == np.float64 and r.frames.dtype == np.int64
    assert r.lines.dtype == np.int64 and r.units is None
    # the lines point at the rows they came from: read them back from the text
    file_lines = text.split("\n")
    for t, k in zip(*np.nonzero(r.lines >= 0), strict=True):
        fields = file_lines[r.lines[t, k] - 1].split(",")
        assert int(fields[2]) == r.frames[t] and float(fields[1]) == r.points[t, k, 2]


def test_long_form_nan_text_is_a_nan_row_and_inf_passes(tmp_path):
    r = _csvfile.read_points(_write(tmp_path, "frame,x,y,z\n0,nan,NaN,nan\n0,1,inf,-inf\n"))
    assert np.all(np.isnan(r.points[0, 0]))
    np.testing.assert_array_equal(r.points[0, 1], [1.0, np.inf, -np.inf])
    np.testing.assert_array_equal(r.lines, [[2, 3]])


@pytest.mark.parametrize("delimiter", [";", "\t", "|"])
def test_delimiters_read_as_comma(tmp_path, delimiter):
    rows = ["frame,x [mm],y [mm],z [mm],note", "3,1.5,-2,3e-3,a", "5,4,5,6,b", "3,7,8,9,c",
            "4,0.25,0.5,0.75,d"]
    comma = _csvfile.read_points(_write(tmp_path, "\n".join(rows) + "\n", "c.csv"))
    other = _csvfile.read_points(
        _write(tmp_path, "\n".join(r.replace(",", delimiter) for r in rows) + "\n", "o.csv")
    )
    for a, b in zip(comma, other, strict=True):
        np.testing.assert_array_equal(a, b)
    assert other.units == "mm"
    np.testing.assert_array_equal(other.frames, [3, 4, 5])
    np.testing.assert_array_equal(other.points[0], [[1.5, -2, 3e-3], [7, 8, 9]])
    np.testing.assert_array_equal(other.lines, [[2, 4], [5, -1], [3, -1]])


def test_quoting_crlf_bom_and_trailing_delimiters(tmp_path):
    text = '\ufeff"Frame","X","Y","Z"\r\n1,1,2,3,\r\n,,,\r\n2,"4",5,6\r\n'
    r = _csvfile.read_points(_write(tmp_path, text))
    np.testing.assert_array_equal(r.points[:, 0], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(r.lines, [[2], [4]])  # the ",,," row is a blank one


# --------------------------------------------------------------------------- wide form


_WIDE_BODY = [  # frame, marker 1, marker 2, marker 3 (None: empty fields)
    (10, (1, 2, 3), None, (7, 8, 9)),
    (11, (0, 0, 0), (4, 5, 6), None),  # (0, 0, 0): how exports write a lost marker
    (13, ("nan", "nan", "nan"), ("NaN", 5, 6), (0.5, 0, -1)),  # a partial NaN: not seen
    (14, None, None, None),
]


def _wide_text(names, delimiter=","):
    out = [delimiter.join(["Frame"] + names)]
    for frame, *markers in _WIDE_BODY:
        fields = [str(frame)]
        for mk in markers:
            fields += ["", "", ""] if mk is None else [str(v) for v in mk]
        out.append(delimiter.join(fields))
    return "\n".join(out) + "\n"


_WIDE_NAMES = {
    "X1": [f"{a}{k}" for k in (1, 2, 3) for a in "XYZ"],
    "Marker1:X": [f"Marker{k}:{a}" for k in (1, 2, 3) for a in "XYZ"],
    "Marker1 X": [f"Marker{k} {a}" for k in (1, 2, 3) for a in "XYZ"],
    "marker1_x": [f"marker{k}_{a}" for k in (1, 2, 3) for a in "xyz"],
    "x_1": [f"{a}_{k}" for k in (1, 2, 3) for a in "xyz"],
    "X,Y,Z repeated": [a for _ in (1, 2, 3) for a in "XYZ"],
}


@pytest.mark.parametrize("style", list(_WIDE_NAMES))
def test_wide_form_gaps_and_zero_triplets_are_not_seen(tmp_path, style):
    r = _csvfile.read_points(_write(tmp_path, _wide_text(_WIDE_NAMES[style])))
    nan = [np.nan] * 3
    np.testing.assert_array_equal(r.frames, [10, 11, 12, 13, 14])
    # seen markers fill a frame's rows in column order
    want = np.array([[[1, 2, 3], [7, 8, 9]], [[4, 5, 6], nan], [nan, nan],
                     [[0.5, 0, -1], nan], [nan, nan]])
    np.testing.assert_array_equal(r.points, want)
    np.testing.assert_array_equal(r.lines, [[2, 2], [3, -1], [-1, -1], [4, -1], [-1, -1]])
    assert r.units is None


def test_wide_form_semicolons_units_other_columns_and_a_half_triplet(tmp_path):
    names = [f"Marker{k} {a} (mm)" for k in (1, 2, 3) for a in "XYZ"]
    text = _wide_text(names, ";").replace("Frame;", "Frame;Time;Residual X;", 1)
    body = text.split("\n")
    body[1:-1] = [b.replace(";", ";0.1;9;", 1) for b in body[1:-1]]  # Time, Residual X
    r = _csvfile.read_points(_write(tmp_path, "\n".join(body)))
    plain = _csvfile.read_points(_write(tmp_path, _wide_text(_WIDE_NAMES["X1"]), "p.csv"))
    np.testing.assert_array_equal(r.points, plain.points)
    np.testing.assert_array_equal(r.lines, plain.lines)
    assert r.units == "mm"


def test_wide_form_with_no_marker_seen_is_empty(tmp_path):
    with pytest.raises(ValueError, match="empty recording"):
        _csvfile.read_points(_write(tmp_path, "Frame,X1,Y1,Z1\n1,,,\n2,0,0,0\n"))


# --------------------------------------------------------------------------- units


@pytest.mark.parametrize(
    "names, unit",
    [
        ("x,y,z", None),
        ("x_mm,y_mm,z_mm", "mm"),
        ("x [mm],y [mm],z [mm]", "mm"),
        ("x (mm),y (mm),z (mm)", "mm"),
        ("x_m,y_m,z_m", "m"),
        ("X(m),Y(m),Z(m)", "m"),
        ("X [CM],Y [CM],Z [CM]", "cm"),
        ("X1_mm,Y1_mm,Z1_mm", "mm"),
    ],
)
def test_unit_suffix(tmp_path, names, unit):
    r = _csvfile.read_points(_write(tmp_path, f"frame,{names}\n0,1,2,3\n"))
    assert r.units == unit
    np.testing.assert_array_equal(r.points, [[[1, 2, 3]]])  # numbers as in the file


@pytest.mark.parametrize("names", ["x_mm,y_mm,z_m", "x [mm],y [mm],z", "X1_m,Y1_m,Z1_cm"])
def test_mixed_units_are_an_error(tmp_path, names):
    with pytest.raises(ValueError, match="different units") as e:
        _csvfile.read_points(_write(tmp_path, f"frame,{names}\n0,1,2,3\n"))
    assert str(e.value).startswith(f"'{tmp_path / 'rec.csv'}': ")


# --------------------------------------------------------------------------- columns


@pytest.mark.parametrize("columns", [("time", "px", "py", "pz"), "TIME, px,py,pz"])
def test_columns_maps_other_names(tmp_path, columns):
    text = "# t in frames\ntime;pz;px;py;x\n5;3;1;2;99\n7;6;4;5;99\n5.0;9;7;8;99\n"
    r = _csvfile.read_points(_write(tmp_path, text), columns)
    np.testing.assert_array_equal(r.frames, [5, 6, 7])
    np.testing.assert_array_equal(r.points[0], [[1, 2, 3], [7, 8, 9]])
    np.testing.assert_array_equal(r.points[2, 0], [4, 5, 6])
    np.testing.assert_array_equal(r.lines, [[3, 5], [-1, -1], [4, -1]])


def test_columns_errors(tmp_path):
    path = _write(tmp_path, "time,px,py,pz\n0.25,1,2,3\n")
    with pytest.raises(ValueError, match=r"lacks column\(s\) pw .*time,px,py,pz"):
        _csvfile.read_points(path, "time,px,py,pw")
    with pytest.raises(ValueError, match="line 2, column 'time'.*whole numbers"):
        _csvfile.read_points(path, "time,px,py,pz")
    with pytest.raises(ValueError, match="4 columns"):
        _csvfile.read_points(path, ("time", "px"))
    # without the mapping a time column is not a frame number
    with pytest.raises(ValueError, match=r"lacks column\(s\) frame"):
        _csvfile.read_points(_write(tmp_path, "time,x,y,z\n0,1,2,3\n", "t.csv"))


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "text, message",
    [
        ("frame,x,y,z\n0,1,2,3\n1,1,two,3\n", "line 3, column 'y': 'two' is not a number"),
        ("# a\n# b\nframe,x,y,z\n\n0,1,2,3\n0,1,2,abc\n",
         "line 6, column 'z': 'abc' is not a number"),
        ("frame,x,y,z\n0,1,2,3\n0, ,2,3\n", "line 3, column 'x' is empty"),
        ("frame,x,y,z,q\n0,1,2,3,4\n\n0,1,2\n", "line 4 has 3 fields, the header has 5"),
        # the earliest bad field of the file is the one named
        ("frame,x,y,z\n0,1,2,3\n0,1,2,z3\n0,x1,2,3\n", "line 3, column 'z'"),
        ("Frame,X1,Y1,Z1\n1,1,2,3\n1.5,1,2,3\n", "line 3, column 'Frame': '1.5'"),
        ("Frame,X1,Y1,Z1\n1,1,2,3\n,1,2,3\n", "line 3, column 'Frame' is empty"),
        ("Frame;X1;Y1;Z1\n1;1;2;3\n2;;;\n3;1;y;3\n", "line 4, column 'Y1': 'y' is not"),
        ("frame,x,y\n0,1,2\n", "lacks column(s) z (needs a frame column"),
        ("frame,x,y\n0,1,2\n", "found frame,x,y"),
        ("Frame,X1,Y1\n0,1,2\n", "lacks column(s) x,y,z"),
        ("frame,x,y,z\n", "empty recording"),
        ("frame,x,y,z\n0,1,2,3\n9999999999999,1,2,3\n", "GiB; check the frame column"),
        ("frame,X1,Y1,Z1,X1\n0,1,2,3,4\n", "twice: X1, X1"),
        ("frame,x,y,z,x\n0,1,2,3,4\n", "x 2 times"),
    ],
)
def test_errors_name_path_line_and_column(tmp_path, text, message):
    path = _write(tmp_path, text, "bad.csv")
    with pytest.raises(ValueError) as e:
        _csvfile.read_points(path)
    assert message in str(e.value)
    assert str(e.value).startswith(f"'{path}': ") and "\n" not in str(e.value)


# --------------------------------------------------------------------------- io


def test_io_read_points_passes_columns_and_returns_lines_and_units(tmp_path):
    path = _write(tmp_path, "#!\nt|p_x [mm]|p_y [mm]|p_z [mm]\n2|1|2|3\n2|4|5|6\n")
    rec = io.read_points(path, units="mm", columns="t,p_x [mm],p_y [mm],p_z [mm]")
    np.testing.assert_array_equal(rec.frames, [2])
    np.testing.assert_allclose(rec.chunk(0, 1), [[[1e-3, 2e-3, 3e-3], [4e-3, 5e-3, 6e-3]]])
    np.testing.assert_array_equal(rec.lines, [[3, 4]])
    assert rec.declared_units == "mm" and rec.to_metres == 1e-3
    np.save(tmp_path / "a.npy", np.zeros((2, 1, 3)))
    other = io.read_points(tmp_path / "a.npy")
    assert other.lines is None and other.declared_units is None
