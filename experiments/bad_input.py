"""Bad files through the command line: what a user sees for each kind of damage.

Every kind of bad input is written into a fresh folder, from a valid recording of 6 frames
of 5 rows (``dlojax.io.write_points``), and handed to the command in-process
(``dlojax.cli.main``), as a user would: ``label`` (the recording, ``--anchor-track``,
``--params``), ``evaluate`` (the estimate, the truth) and ``fit``. For each kind: how many
files were tried, their exit statuses, the one line on stderr (temporary folders left
out of the path), and whether anything was left in the output folder.

Damage a file format cannot show (npy, CSV and C3D keep no checksum; a CSV cut between
rows is a shorter CSV) is read as the numbers it holds and labelled; the table says so.
Labeling compiles once (``--markers 4 --spacing 0.1 --no-refine --chunk 8``, ~20 s).

    python3 -m experiments.bad_input

Writes experiments/results/bad_input.md.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io as pyio
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from dlojax import cli, io, learn
from dlojax.report import markdown_table
from dlojax.spec import DLOSpec
from experiments import _common

T, M = 6, 5
LABEL = ["--markers", "4", "--spacing", "0.1", "--no-refine", "--chunk", "8", "--no-progress"]


def _points():
    p = np.random.default_rng(3).normal(scale=0.2, size=(T, M, 3))
    p[:, -1] = np.nan
    p[2, 1] = np.nan
    return p


def _line():
    """A straight static cable of 4 markers 0.1 m apart (and a NaN row)."""
    p = np.full((T, M, 3), np.nan)
    p[:, :4] = np.stack([np.arange(4) * 0.1, np.zeros(4), np.full(4, 0.5)], -1)
    return p


def _npy_bytes(a) -> bytes:
    buf = pyio.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _valid(d: Path, ext: str) -> bytes:
    """The bytes of a valid recording (``.npzc``: an npz of compressed members)."""
    path = d / ("v.npz" if ext == ".npzc" else f"v{ext}")
    if ext == ".npzc":
        np.savez_compressed(path, points=_points(), frame=np.arange(T), units=np.array("m"))
    else:
        io.write_points(path, _points())
    data = path.read_bytes()
    path.unlink()
    return data


def _regions(ext, data):
    """(header, data) byte ranges of a valid recording's bytes."""
    if ext in (".npy", ".npz"):
        start = data.find(_points().tobytes())
        return (0, start), (start, start + _points().nbytes)
    if ext == ".npzc":
        info = zipfile.ZipFile(pyio.BytesIO(data)).getinfo("points.npy")
        name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26:][:4])
        start = info.header_offset + 30 + name_len + extra_len
        return (0, start + 16), (start + 16, start + info.compress_size)
    if ext == ".csv":
        nl = data.index(b"\n") + 1
        return (0, nl), (nl, len(data))
    start = (struct.unpack("<H", data[16:18])[0] - 1) * 512  # C3D header word 9
    return (0, start), (start, start + T * M * 16)


def _corrupt(data, lo, hi, seed, n=8) -> bytes:
    r = np.random.default_rng(seed)
    out = bytearray(data)
    for i in r.integers(lo, hi, n):
        out[i] = (out[i] + int(r.integers(1, 256))) % 256
    return bytes(out)


# --------------------------------------------------------------------------- the kinds

# A kind: (input, kind of damage, notes, makers). A maker writes one bad file into a folder
# and returns (the damaged path, the argv of the command, the command's name).


def _rec(name, data):
    def make(d):
        path = d / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path, ["label", path, *LABEL, "--out", d / "out" / "est.npz"], "label"
    return make


def _rec_arrays(name, **arrays):
    def make(d):
        path = d / name
        np.save(path, arrays["points"]) if name.endswith(".npy") else np.savez(path, **arrays)
        return path, ["label", path, *LABEL, "--out", d / "out" / "est.npz"], "label"
    return make


def _with_valid_recording(option, make_file, command="label"):
    """A damaged file for ``option`` beside a valid recording."""
    def make(d):
        rec = d / "rec.npz"
        io.write_points(rec, _points())
        path = make_file(d)
        if command == "label":
            argv = ["label", rec, *LABEL, option, path, "--out", d / "out" / "est.npz"]
        else:
            argv = ["fit", rec, "--markers", "4", "--spacing", "0.1", option, path,
                    "--out", d / "out" / "p.npz"]
        return path, argv, command
    return make


def _params(**change):
    def make_file(d):
        from dlojax import field as F

        path = d / "p.npz"
        learn.save_params(path, F.default_params(), DLOSpec(4, 0.1), {})
        with np.load(path) as z:
            members = {k: z[k] for k in z.files}
        members.update(change)
        np.savez(path, **{k: v for k, v in members.items() if v is not None})
        return path
    return make_file


def _bytes_file(name, data):
    def make_file(d):
        (d / name).write_bytes(data)
        return d / name
    return make_file


def _estimate_arrays():
    rng = np.random.default_rng(1)
    return {"markers": rng.normal(size=(T, 4, 3)), "curve": rng.normal(size=(T, 9, 3)),
            "order": np.tile(np.arange(4), (T, 1)),
            "labels": np.tile(np.r_[np.arange(4), -1], (T, 1)), "visible": np.ones((T, 4), bool),
            "length": np.float64(0.3), "ok": np.ones(T, bool), "units": np.array("m")}


def _evaluate(which, make_file):
    """``evaluate EST TRUTH`` with ``which`` ('estimate' or 'truth') damaged."""
    def make(d):
        good = d / ("truth.npz" if which == "estimate" else "est.npz")
        np.savez(good, **_estimate_arrays())
        path = make_file(d)
        argv = ["evaluate", path, good] if which == "estimate" else ["evaluate", good, path]
        return path, argv, "evaluate"
    return make


def _kinds(d: Path):
    kinds = []
    names = {".npz": "`.npz` (stored)", ".npzc": "`.npz` (compressed)", ".npy": "`.npy`",
             ".csv": "CSV", ".c3d": "C3D"}
    for ext, name in names.items():
        data = _valid(d, ext)
        (_, h), (a, b) = _regions(ext, data)
        fname = "rec" + (".npz" if ext == ".npzc" else ext)
        header_cuts = [1, 100, 511, 700, h - 1] if ext == ".c3d" else [1, 7, h // 2, h - 1]
        data_cuts = [a + 8, (a + b) // 2, b - 4]
        if ext == ".csv":
            kinds.append((name, "truncated inside the header", "",
                          [_rec(fname, data[:k]) for k in header_cuts]))
            kinds.append((name, "truncated inside the data", "a CSV has no length: cut "
                          "between rows it is a shorter recording, inside the last number "
                          "that number is shortened; cut inside a row, that line is named",
                          [_rec(fname, data[:k]) for k in data_cuts + [b - 1]]))
        else:
            cuts = header_cuts + data_cuts
            note = {".npz": "cut anywhere, an .npz loses the zip directory at its end",
                    ".npzc": "", ".npy": "the header's shape against the bytes that follow",
                    ".c3d": "the frames ezc3d read against the header's frame count (ezc3d "
                            "reads a cut file as a shorter one)"}[ext]
            kinds.append((name, f"truncated at {len(header_cuts)} offsets in the header, "
                          f"{len(data_cuts)} in the data", note,
                          [_rec(fname, data[:k]) for k in cuts]))
        notes = {
            (".npz", "header"): "a byte of the zip's local header no reader uses (its "
                                "time stamp) would pass, the data read exactly",
            (".npz", "data"): "the stored member's CRC-32 is checked: damaged data refused",
            (".npzc", "data"): "the deflate stream or its CRC-32 fails",
            (".npy", "data"): "no checksum: damaged numbers are read as numbers, labelled",
            (".csv", "data"): "a digit changed to another digit would read as that number",
            (".c3d", "header"): "the parameter section is checked before ezc3d reads it "
                                "(ezc3d crashed the process on some damaged ones)",
            (".c3d", "data"): "no checksum: damaged point data are read as numbers, here "
                              "far off the spacing's scale",
        }
        for region, (lo, hi) in zip(("header", "data"), _regions(ext, data)):
            note = notes.get((ext, region), "")
            kinds.append((name, f"8 random bytes changed in the {region}", note,
                          [_rec(fname, _corrupt(data, lo, hi, seed)) for seed in range(4)]))
    npy = _npy_bytes(_points())
    kinds.append(("`.npz`", "the member 'points' cut short inside an intact zip", "",
                  [(lambda k, c: lambda dd: _rec("rec.npz", _zip_member(npy[:k], c))(dd))(k, c)
                   for k in (3, 127, 136, 428) for c in (False, True)]))
    for ext in (".npz", ".npy", ".csv", ".c3d"):
        kinds.append((f"`{ext}`" if ext != ".csv" else "CSV", "empty file", "",
                      [_rec("rec" + ext, b"")]))
    for ext in (".npz", ".npy", ".csv", ".c3d"):
        others = [src for src in (".npz", ".npy", ".csv", ".c3d") if src != ext]
        kinds.append((f"`{ext}`" if ext != ".csv" else "CSV",
                      f"another format under the extension ({', '.join(others)})", "",
                      [_rec("rec" + ext, _valid(d, src)) for src in others]))
    kinds.append(("CSV", "random bytes, UTF-16 text", "",
                  [_rec("rec.csv", np.random.default_rng(0).bytes(300)),
                   _rec("rec.csv", "frame,x,y,z\n0,1,2,3\n".encode("utf-16"))]))
    p = _points()
    kinds.append(("`.npz`", "no array 'points' (or none at all)", "",
                  [_rec_arrays("rec.npz", pts=p), _rec_arrays("rec.npz")]))
    dtypes = {"strings": np.full((T, M, 3), "1.5"), "objects": p.astype(object),
              "complex": p.astype(complex), "bool": np.isfinite(p)}
    shapes = {"(T, M)": p[..., 0], "(T, M, 2)": p[..., :2],
              "(T, M, 4)": np.concatenate([p, p[..., :1]], -1), "0-d": np.float64(1)}
    for ext in (".npz", ".npy"):
        kinds.append((f"`{ext}`", "points of dtype " + ", ".join(dtypes), "",
                      [_rec_arrays("rec" + ext, points=a) for a in dtypes.values()]))
        kinds.append((f"`{ext}`", "points of shape " + ", ".join(shapes), "",
                      [_rec_arrays("rec" + ext, points=a) for a in shapes.values()]))
    frames = {"not whole numbers": np.arange(T) + 0.5, "going backwards": np.arange(T)[::-1],
              "repeated": np.array([0, 1, 1, 2, 3, 4]), "of dtype strings": np.array(["a"] * T),
              "of another length": np.arange(T - 1)}
    for what, f in frames.items():
        kinds.append(("`.npz`", f"'frame' {what}", "" if what != "going backwards" else
                      "an npz's frames must increase (a labelled CSV of them would not "
                      "read back)", [_rec_arrays("rec.npz", points=p, frame=f)]))
    kinds.append(("`.npz`", "'rate' a string, 'units' unknown", "",
                  [_rec_arrays("rec.npz", points=p, rate=np.array("fast")),
                   _rec_arrays("rec.npz", points=p, units=np.array("furlong"))]))
    csv = {
        "text in numeric columns (long, wide, decimal comma, empty field)": [
            "frame,x,y,z\n0,1,2,3\n0,abc,2,3\n", "Frame,X1,Y1,Z1\n0,1,2,3\n1,1,n/a,3\n",
            "frame;x;y;z\n0;0,5;1;2\n", "frame,x,y,z\n0,1,,3\n"],
        "frame column not whole numbers (1.5, 1e300, text)": [
            "frame,x,y,z\n0,1,2,3\n1.5,1,2,3\n", "frame,x,y,z\n0,1,2,3\n1e300,1,2,3\n",
            "frame,x,y,z\n0,1,2,3\none,1,2,3\n"],
        "frame numbers far apart (0 and 1e12)": ["frame,x,y,z\n0,1,2,3\n1000000000000,1,2,3\n"],
        "one row a frame, a frame on two rows": ["Frame,X1,Y1,Z1\n0,1,2,3\n1,1,2,3\n1,4,5,6\n"],
    }
    for what, texts in csv.items():
        kinds.append(("CSV", what, "", [_rec("rec.csv", t) for t in texts]))
    back = _line()[::-1].copy()
    rows = "\n".join(f"{f},{x:.3f},{y:.3f},{z:.3f}" for f in range(T - 1, -1, -1)
                     for x, y, z in back[f, :4])
    kinds.append(("CSV", "frame column going backwards", "rows of a frame may be anywhere in "
                  "a long CSV: sorted, labelled", [_rec("rec.csv", "frame,x,y,z\n" + rows + "\n")]))
    inf, huge = _line(), _line()
    inf[2, 1, 0] = np.inf
    huge[3, 4] = (1e30, 0, 0.5)
    huge[4, 2] = 1e30
    kinds.append(("`.npz`", "inf in one coordinate", "flagged in its frame only (status "
                  "'non-finite coordinates'), every other frame labelled",
                  [_anchored(inf)]))
    kinds.append(("`.npz`", "1e30 in a stray and in a marker", "a detection 1e30 m away: "
                  "left out as a stray (its marker's slot filled in); both frames ok",
                  [_anchored(huge)]))
    kinds.append(("`.npz`", "every coordinate x 1e30 (a unit mistake)", "the spacing check, "
                  "before any work", [_rec_arrays("rec.npz", points=_line() * 1e30)]))
    kinds.append(("`.npz`", "every coordinate inf", "written, every frame 'non-finite "
                  "coordinates'; exit 3: most frames could not be labelled",
                  [_anchored(np.full((T, M, 3), np.inf))]))
    anchors = {"(T-1, 3)": np.zeros((T - 1, 3)), "(T, 2)": np.zeros((T, 2)),
               "0-d": np.float64(0), "strings": np.full((T, 3), "0"),
               "objects": np.zeros((T, 3)).astype(object), "complex": np.zeros((T, 3), complex)}
    kinds.append(("`--anchor-track`", "shape or dtype " + ", ".join(anchors), "",
                  [_with_valid_recording("--anchor-track", _np_file("a.npy", a))
                   for a in anchors.values()]))
    a_npy = _npy_bytes(np.zeros((T, 3)))
    kinds.append(("`--anchor-track`", "truncated (header, data), empty, a CSV or an npz "
                  "named .npy", "",
                  [_with_valid_recording("--anchor-track", _bytes_file("a.npy", b))
                   for b in (a_npy[:30], a_npy[:-20], b"", b"x,y,z\n0,0,0\n", _valid(d, ".npz"))]))
    kinds.append(("`--params`", "not a parameter file (a recording, a CSV, an .npy, empty)",
                  "the path twice: cli.py prefixes load_fit's message, which names it",
                  [_with_valid_recording("--params", _bytes_file("p.npz", b))
                   for b in (_valid(d, ".npz"), b"frame,x\n", _npy_bytes(np.zeros(3)), b"")]))
    kinds.append(("`--params`", "truncated at 30, 1500 and end-10 bytes", "",
                  [_with_valid_recording("--params", _cut_params(k)) for k in (30, 1500, -10)]))
    kinds.append(("`--params`", "format, version, a leaf (missing, shape, strings, NaN, "
                  "objects), n_markers, meta", "",
                  [_with_valid_recording("--params", _params(**c)) for c in (
                      {"format": np.array("other")}, {"version": np.array("three")},
                      {"version": np.array(99)}, {"param_sigma_chol": None},
                      {"param_sigma_chol": np.zeros(7)},
                      {"param_sigma_chol": np.array(["a", "b", "c"])},
                      {"param_sigma_chol": np.full(3, np.nan)},
                      {"param_sigma_chol": np.zeros(3).astype(object)},
                      {"n_markers": np.array(1)}, {"meta": np.array("{mode: fit")})]))
    est_bad = {"a recording": _valid(d, ".npz"), "a CSV": b"frame,x\n", "empty": b""}
    kinds.append(("`evaluate` estimate", "not an estimate (" + ", ".join(est_bad) + ")", "",
                  [_evaluate("estimate", _bytes_file("est.npz", b)) for b in est_bad.values()]))
    kinds.append(("`evaluate` estimate", "markers strings, of shape (T, N), frames "
                  "disagreeing, units unknown", "",
                  [_evaluate("estimate", _np_file("est.npz", None, **c)) for c in (
                      {"markers": np.full((T, 4, 3), "a")}, {"markers": np.zeros((T, 4))},
                      {"ok": np.ones(T + 3, bool)}, {"units": np.array("furlong")})]))
    kinds.append(("`evaluate` estimate", "a labelled CSV with text, a huge slot, a short row",
                  "", [_evaluate("estimate", _csv_estimate(e)) for e in (
                      lambda ls: _field(ls, "x_m", "abc"), lambda ls: _field(ls, "slot", "1e9"),
                      lambda ls: [*ls[:2], "0,1", *ls[2:]])]))
    kinds.append(("`evaluate` estimate", "a C3D truncated, a recording C3D", "",
                  [_evaluate("estimate", _c3d_estimate(cut)) for cut in (True, False)]))
    kinds.append(("`evaluate` truth", "truncated, a recording, markers strings", "",
                  [_evaluate("truth", f) for f in (
                      _bytes_file("truth.npz", _valid(d, ".npz")[:500]),
                      _bytes_file("truth.npz", _valid(d, ".npz")),
                      _np_file("truth.npz", None, markers=np.full((T, 4, 3), "a")))]))
    kinds.append(("`fit` recording", "truncated, objects, wrong shape, frames backwards", "",
                  [_as_fit(_rec("rec.npz", _valid(d, ".npz")[:700])),
                   _as_fit(_rec_arrays("rec.npz", points=p.astype(object))),
                   _as_fit(_rec_arrays("rec.npz", points=p[..., :2])),
                   _as_fit(_rec_arrays("rec.npz", points=p, frame=np.arange(T)[::-1]))]))
    kinds.append(("`fit --truth`", "truncated, no truth in it, objects", "",
                  [_with_valid_recording("--truth", f, "fit") for f in (
                      _bytes_file("t.npz", _valid(d, ".npz")[:500]),
                      _bytes_file("t.npz", _valid(d, ".npz")),
                      _np_file("t.npz", None, labels=np.zeros((T, M)).astype(object)))]))
    kinds.append(("`fit --anchor-track`, `--init`", "a CSV named .npy, a truncated "
                  "parameter file", "",
                  [_with_valid_recording("--anchor-track", _bytes_file("a.npy", b"x,y,z\n"),
                                         "fit"),
                   _with_valid_recording("--init", _cut_params(1500), "fit")]))
    return kinds


def _zip_member(raw, compress):
    buf = pyio.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        z.writestr("points.npy", raw)
        z.writestr("frame.npy", _npy_bytes(np.arange(T)))
    return buf.getvalue()


def _anchored(points):
    def make(d):
        path = d / "rec.npz"
        io.write_points(path, points)
        return path, ["label", path, *LABEL, "--anchor", "0", "0", "0.5", "--out",
                      d / "out" / "est.npz"], "label"
    return make


def _np_file(name, a, **arrays):
    def make_file(d):
        path = d / name
        if name.endswith(".npy"):
            np.save(path, a)
        else:
            np.savez(path, **{**_estimate_arrays(), **arrays})
        return path
    return make_file


def _cut_params(k):
    def make_file(d):
        path = _params()(d)
        path.write_bytes(path.read_bytes()[:k])
        return path
    return make_file


def _field(lines, column, value, row=1):
    head, cells = lines[0].split(","), lines[row].split(",")
    cells[head.index(column)] = value
    return [*lines[:row], ",".join(cells), *lines[row + 1:]]


def _write_estimate(path):
    from dlojax.spec import Estimate

    e = _estimate_arrays()
    io.write_estimate(path, Estimate(
        order=e["order"].astype(np.int32), labels=e["labels"].astype(np.int32),
        markers=e["markers"].astype(np.float32), curve=e["curve"].astype(np.float32),
        score=np.zeros(T, np.float32), ok=e["ok"], status=np.zeros(T, np.int32),
        confidence=np.ones(T, np.float32)))


def _csv_estimate(edit):
    def make_file(d):
        path = d / "est.csv"
        _write_estimate(path)
        path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
        return path
    return make_file


def _c3d_estimate(cut):
    def make_file(d):
        path = d / "est.c3d"
        if cut:
            _write_estimate(path)
            path.write_bytes(path.read_bytes()[:1900])
        else:
            io.write_points(path, _points())
        return path
    return make_file


def _as_fit(make):
    def fit(d):
        path, _, _ = make(d)
        return path, ["fit", path, "--markers", "4", "--spacing", "0.1", "--out",
                      d / "out" / "p.npz"], "fit"
    return fit


# --------------------------------------------------------------------------- running


def _run(make, root: Path):
    """One try in a fresh folder: (exit status, the line the user sees, files left)."""
    d = Path(tempfile.mkdtemp(dir=root))
    (d / "out").mkdir()
    path, argv, command = make(d)
    err, out = pyio.StringIO(), pyio.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = cli.main([str(a) for a in argv])
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    if rc == 0:  # the summary; for 3 the check's line, printed last
        seen = (out.getvalue().splitlines() or [""])[0]
    else:
        seen = (lines or [""])[-1 if rc == 3 else 0]
    if rc == 1 and len(lines) != 1:
        seen += f" (+{len(lines) - 1} more lines)"
    left = sorted(p.name for p in (d / "out").iterdir())
    seen = seen.replace(f"{d}/", "").replace(str(d), "")
    return rc, seen, left, command


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.parse_args(argv)
    rows, problems = [], []
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        for what, damage, note, makers in _kinds(root):
            results = [_run(m, root) for m in makers]
            statuses = collections.Counter(r[0] for r in results)
            status = ", ".join(f"{rc} ({n} of {len(results)})" if len(statuses) > 1 or
                               len(results) > 1 else str(rc) for rc, n in sorted(statuses.items()))
            common = statuses.most_common(1)[0][0]
            seen = next(r[1] for r in results if r[0] == common)
            left = [r for r in results if r[0] == 1 and r[2]]
            if left:
                problems.append(f"{what}, {damage}: left {left[0][2]} in the output folder")
            rows.append({"input": what, "kind of damage": damage,
                         "how many tried": str(len(results)), "exit status": status,
                         "what the user sees": "`" + seen.replace("|", "\\|") + "`"
                         if seen else "", "notes": note})
    table = markdown_table(rows)
    notes = (f"`{_common.command_line('bad_input', argv)}`; each try a fresh folder, the "
             "command run in-process (`dlojax.cli.main`), the output in a folder of its own "
             "(`--out out/est.npz`). Exit status 1: one line on stderr, nothing written "
             "(checked: no output, partial file or work folder left in any try" +
             (": " + "; ".join(problems) if problems else "") + "); 0: labelled and "
             "written (the line is the summary); 3: written, the checks say most frames "
             "failed. Damage a format cannot show is read as what it holds: an .npy, a C3D "
             "or a CSV keep no checksum, and a CSV cut between rows is a shorter CSV. A "
             "1e30 coordinate is a detection 1e30 m away, not a file error: the labeler "
             "leaves it out as a stray (its float32 distances are large but finite). "
             "`--params`: cli.py's `parameter file 'P' cannot be read:` prefix repeats "
             "the path load_fit's message already names.")
    _common.write("bad_input", "Bad files through the command line", table, notes)


if __name__ == "__main__":
    main()
