"""Every notebook in notebooks/ runs top to bottom in a fresh kernel, on the CPU, without errors,
and is committed without outputs."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_the_notebooks_are_there():
    assert [p.name for p in NOTEBOOKS] == ["01_quickstart.ipynb", "02_parameter_sweep.ipynb", "03_accuracy.ipynb",
                                             "04_speed_and_reuse.ipynb", "05_your_own_estimator.ipynb",
                                             "06_screen_space_error.ipynb", "07_tuning.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code), "commit notebooks without outputs"
    assert any('DEVICE = "cpu"' in c.source for c in code)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    # Errors raise above; check that the figures and images were shown, not just computed.
    shown = [o for c in code for o in c.outputs if o.output_type in ("display_data", "execute_result")]
    assert any("image/png" in o.get("data", {}) for o in shown)


def test_the_notebooks_extra_brings_what_the_notebooks_import():
    """`pip install -e ".[notebooks]"` is enough to open and run them: JupyterLab, a kernel, a
    runner, and every package a notebook imports is a dependency of the package or of that extra."""
    import ast
    import re
    import sys
    from importlib.metadata import packages_distributions

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    project = tomllib.loads((NOTEBOOKS[0].parents[1] / "pyproject.toml").read_text())["project"]

    def names(requirements):
        return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requirements}

    extra = names(project["optional-dependencies"]["notebooks"])
    assert {"jupyterlab", "ipykernel", "nbconvert", "nbclient"} <= extra
    allowed = extra | names(project["dependencies"]) | {"hbao-warp"}
    distributions = packages_distributions()
    for path in NOTEBOOKS:
        for cell in nbformat.read(path, as_version=4).cells:
            if cell.cell_type != "code":
                continue
            source = "\n".join(line for line in cell.source.splitlines() if not line.startswith("%"))
            for node in ast.walk(ast.parse(source)):
                modules = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
                for module in modules:
                    top = module.split(".")[0]
                    if top in sys.stdlib_module_names or top == "hbao_warp":
                        continue
                    provided = {d.lower().replace("_", "-") for d in distributions.get(top, [])}
                    assert provided & allowed, f"{path.name} imports {module}, which no declared dependency provides"
