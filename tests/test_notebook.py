"""The tutorial notebook is part of the documentation: its code cells must run as written."""

import contextlib
import io
import json
import pathlib
import re

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))
TUTORIAL = pathlib.Path(__file__).parents[1] / "notebooks" / "tutorial.ipynb"


def _code_cells(path):
    return [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    # Executes every code cell in order in one namespace, as a kernel would, from a
    # scratch directory so that files the tutorial writes land there.
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    # What a cell prints must read as what the committed notebook shows for it, numbers
    # aside (they may move with the platform): outputs of cells since changed fail here.
    namespace = {"__name__": "__main__"}
    for i, cell in enumerate(_code_cells(path)):
        source = "".join(cell["source"])
        lines = [ln for ln in source.splitlines() if not ln.lstrip().startswith(("%", "!"))]
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            exec(compile("\n".join(lines), f"{path.name}[code cell {i}]", "exec"), namespace)
        if cell.get("execution_count") is not None:
            shown = "".join("".join(o["text"]) for o in cell["outputs"]
                            if o.get("name") == "stdout")
            assert _wording(printed.getvalue()) == _wording(shown), (
                f"code cell {i} now prints {printed.getvalue()!r}; the committed notebook "
                f"shows {shown!r}: execute it again")


def _wording(text):
    return re.sub(r"\s+", " ", re.sub(r"[-+]?\d+(\.\d*)?(e[-+]?\d+)?", "#", text)).strip()


def test_the_tutorial_walks_through_the_api():
    # the README sends readers to the tutorial for these calls; a notebook that no longer
    # makes them (or no notebook, where the test above would run no case) fails here
    assert TUTORIAL in NOTEBOOKS, "notebooks/ must hold tutorial.ipynb"
    code = "".join("".join(c["source"]) for c in _code_cells(TUTORIAL))
    missing = [call for call in ("dlojax.estimate(", "dlojax.label(", "dlojax.reconstruct(",
                                 "fit_", "plotting.plot_frame(", "plotting.animate(")
               if call not in code]
    assert not missing, f"the tutorial no longer calls {missing}"


def test_the_tutorial_is_committed_executed():
    # it is read on the web as committed, so it must hold the outputs of one run from a
    # fresh kernel of the cells as they stand: (re-)execute it with
    # jupyter nbconvert --to notebook --execute --inplace notebooks/tutorial.ipynb
    cells = _code_cells(TUTORIAL)
    counts = [c.get("execution_count") for c in cells]
    assert counts == list(range(1, len(cells) + 1)), (
        f"code cells not run once each, in order, from a fresh kernel: {counts}")
    outputs = [o for c in cells for o in c["outputs"]]
    errors = [o.get("ename") for o in outputs if o["output_type"] == "error"]
    assert not errors, f"the committed run failed: {errors}"
    for i, cell in enumerate(cells):
        source, kinds = "".join(cell["source"]), set()
        for o in cell["outputs"]:
            kinds |= {o.get("name", "")} | set(o.get("data", {}))
        if "print(" in source:
            assert "stdout" in kinds, f"code cell {i} prints, and shows nothing"
        if source.rstrip().endswith("\nfig"):
            assert "image/png" in kinds, f"code cell {i} draws a figure, and shows none"
    assert any("image/png" in o.get("data", {}) for o in outputs)
    text = json.dumps([o.get("text") or o.get("data", {}).get("text/plain") for o in outputs])
    paths = re.findall(r"(?<![\w.])/(?:tmp|work|home|root|Users|private|var)/[^\s\"']*", text)
    assert not paths, f"outputs name the machine that ran them: {paths[:3]}"
    assert TUTORIAL.stat().st_size < 1_500_000, "figures too large for the web view"
