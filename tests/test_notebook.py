"""The tutorial notebook is part of the documentation: its code cells must run as written."""

import json
import pathlib

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    # Executes every code cell in order in one namespace, as a kernel would, from a
    # scratch directory so that files the tutorial writes land there.
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    cells = json.loads(path.read_text())["cells"]
    namespace = {"__name__": "__main__"}
    for i, cell in enumerate(cells):
        if cell["cell_type"] != "code":
            continue
        source = "".join(cell["source"])
        lines = [ln for ln in source.splitlines() if not ln.lstrip().startswith(("%", "!"))]
        exec(compile("\n".join(lines), f"{path.name}[cell {i}]", "exec"), namespace)


def test_the_tutorial_walks_through_the_api():
    # the README sends readers to the tutorial for these calls; a notebook that no longer
    # makes them (or no notebook, where the test above would run no case) fails here
    tutorial = pathlib.Path(__file__).parents[1] / "notebooks" / "tutorial.ipynb"
    assert tutorial in NOTEBOOKS, "notebooks/ must hold tutorial.ipynb"
    code = "".join("".join(c["source"]) for c in json.loads(tutorial.read_text())["cells"]
                   if c["cell_type"] == "code")
    missing = [call for call in ("dlojax.estimate(", "dlojax.label(", "dlojax.reconstruct(",
                                 "fit_") if call not in code]
    assert not missing, f"the tutorial no longer calls {missing}"
